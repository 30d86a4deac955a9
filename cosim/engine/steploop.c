/* Native block of fixed macro steps for the single-rate Jacobi / Gauss-Seidel loops.
 *
 * cosim/engine/steploop.py compiles this file with gcc on first use and calls run_block() through
 * ctypes with the GIL held (pythonfmu FMUs run their Python slaves in this process and take
 * the GIL themselves).  It makes exactly the FMI 2.0 calls the Python loops make, in the same
 * order and with the same values, and does the master's per-step bookkeeping (NaN/Inf guard,
 * recording, power-bond capture) in C, so that a step costs the FMU calls and little else.
 * No Python API is used: nothing here depends on the interpreter's headers.
 *
 * Compiled with -ffp-contract=off: the input transform v * factor + offset must round twice,
 * as numpy's two in-place operations do, for results bit-identical to the Python loops.
 */
#include <math.h>
#include <stddef.h>
#include <stdint.h>

typedef unsigned int fmi2ValueReference;
typedef int (*set_real_fn)(void *, const fmi2ValueReference *, size_t, const double *);
typedef int (*get_real_fn)(void *, const fmi2ValueReference *, size_t, double *);
typedef int (*do_step_fn)(void *, double, double, int);

typedef struct {
    void *component;
    set_real_fn set_real;
    do_step_fn do_step;
    get_real_fn get_real;
    const fmi2ValueReference *in_vr;
    int64_t n_in;
    double *in_vals;
    const fmi2ValueReference *out_vr;
    int64_t n_out;
    double *out_vals;
    const int64_t *src;     /* n_in indices into Y, NULL: no connected input */
    const double *factor;   /* NULL: no linear transform */
    const double *offset;
    int64_t final_step;     /* noSetFMUStatePriorToCurrentPoint */
} unit_t;

/* op codes of one macro step */
enum { OP_SET = 0, OP_STEP = 1, OP_GET = 2 };

typedef struct {
    int64_t n_ops;
    const int64_t *op_code;
    const int64_t *op_unit;
    unit_t *units;
    double *Y;               /* global output vector */
    int64_t n_y;
    double *U;               /* global input vector (the units' in_vals are views into it) */
    /* recording: every dec-th step, Y[rec_idx] into the first n_rec columns of a data row */
    const int64_t *rec_idx;
    int64_t n_rec;
    int64_t dec;
    int64_t row_stride;      /* columns of the data array */
    /* bond capture: U[bu_idx] and Y[by_idx] after each step */
    const int64_t *bu_idx;
    int64_t n_bu;
    const int64_t *by_idx;
    int64_t n_by;
} plan_t;

enum { FAIL_NONE = 0, FAIL_CALL = 1, FAIL_NONFINITE = 2 };

/* Run up to n steps, step k from t = start + k h (k = k0 .. k0 + n - 1).
 *
 * rec_t/rec_data: the next free recorded time and data row (capacity checked by the caller).
 * bu_rows/by_rows: the next free bond-capture rows (NULL when no bond is monitored).
 * Returns the number of completed steps.  On a failure, out[0] = FAIL_CALL with out[1] the op
 * index and out[2] the FMI status, or FAIL_NONFINITE (the step's outputs are not finite; the
 * step is not counted); out[3] = rows recorded.
 */
int64_t run_block(const plan_t *p, int64_t k0, int64_t n, double start, double h, double *rec_t,
                  double *rec_data, double *bu_rows, double *by_rows, int64_t *out)
{
    int64_t rows = 0;
    out[0] = FAIL_NONE;
    for (int64_t s = 0; s < n; ++s) {
        const int64_t k = k0 + s;
        const double t = start + (double)k * h;
        for (int64_t o = 0; o < p->n_ops; ++o) {
            unit_t *u = &p->units[p->op_unit[o]];
            int status = 0;
            switch (p->op_code[o]) {
            case OP_SET:
                if (u->n_in == 0)
                    break;
                if (u->src != NULL) {
                    double *v = u->in_vals;
                    for (int64_t i = 0; i < u->n_in; ++i)
                        v[i] = p->Y[u->src[i]];
                    if (u->factor != NULL) {
                        for (int64_t i = 0; i < u->n_in; ++i)
                            v[i] = v[i] * u->factor[i];
                        for (int64_t i = 0; i < u->n_in; ++i)
                            v[i] = v[i] + u->offset[i];
                    }
                }
                status = u->set_real(u->component, u->in_vr, (size_t)u->n_in, u->in_vals);
                break;
            case OP_STEP:
                status = u->do_step(u->component, t, h, (int)u->final_step);
                break;
            default:
                if (u->n_out == 0)
                    break;
                status = u->get_real(u->component, u->out_vr, (size_t)u->n_out, u->out_vals);
                break;
            }
            if (status > 1) { /* fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending */
                out[0] = FAIL_CALL;
                out[1] = o;
                out[2] = status;
                out[3] = rows;
                return s;
            }
        }
        for (int64_t i = 0; i < p->n_y; ++i) {
            if (!isfinite(p->Y[i])) {
                out[0] = FAIL_NONFINITE;
                out[3] = rows;
                return s;
            }
        }
        if (bu_rows != NULL) {
            double *bu = bu_rows + s * p->n_bu;
            double *by = by_rows + s * p->n_by;
            for (int64_t i = 0; i < p->n_bu; ++i)
                bu[i] = p->U[p->bu_idx[i]];
            for (int64_t i = 0; i < p->n_by; ++i)
                by[i] = p->Y[p->by_idx[i]];
        }
        if ((k + 1) % p->dec == 0) {
            rec_t[rows] = start + (double)(k + 1) * h;
            double *row = rec_data + rows * p->row_stride;
            for (int64_t i = 0; i < p->n_rec; ++i)
                row[i] = p->Y[p->rec_idx[i]];
            ++rows;
        }
    }
    out[3] = rows;
    return n;
}

/* One recorded FMI call, for the benchmark floor (benchmarks/run_benchmarks.py). */
typedef struct {
    int64_t kind;                  /* OP_SET, OP_STEP, OP_GET */
    void *fn;
    void *component;
    const fmi2ValueReference *vr;
    int64_t n;
    double *values;
    double t, h;
    int64_t final_step;
} call_t;

/* Make n recorded calls and nothing else; returns -1, or the index of the first call whose
 * status is worse than fmi2Warning. */
int64_t replay_calls(const call_t *calls, int64_t n)
{
    for (int64_t i = 0; i < n; ++i) {
        const call_t *c = &calls[i];
        int status;
        if (c->kind == OP_SET)
            status = ((set_real_fn)c->fn)(c->component, c->vr, (size_t)c->n, c->values);
        else if (c->kind == OP_STEP)
            status = ((do_step_fn)c->fn)(c->component, c->t, c->h, (int)c->final_step);
        else
            status = ((get_real_fn)c->fn)(c->component, c->vr, (size_t)c->n, c->values);
        if (status > 1)
            return i;
    }
    return -1;
}
