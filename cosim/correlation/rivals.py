"""Rival candidates: two effects that explain the same lines of one record about equally well.

Effects that put lines at the same drive orders can fit one record almost equally well: a
phase-current offset and a K = 2 torque harmonic both give f_e and 3 f_e; a K = 4 harmonic gives
3 f_e and 5 f_e, as the offset does.  At one operating point the loop's ranking by a predicted
criterion is then no evidence for either, and adding the better-ranked one can add a false effect
(docs/correlation.md, "Rivals": at 8 micro-steps, 0.3 A, 80/s a K = 2 harmonic won a record by 4 in
predicted dBIC over the offset that was injected).  So a verified candidate whose rival (shared line,
predicted dBIC within the threshold) exists has the rival verified too: one of them is kept only if
its verified criterion is better by the threshold (strong evidence, as for adding any effect); else
neither is, and the report says which lines the record could not attribute.  Several records at
other operating points (a joint correlation) separate them: their lines move differently with the
step rate.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cosim.correlation.effects import Fit, Proposal
    from cosim.correlation.loop import Accepted, Correlator
    from cosim.correlation.residual import Evaluation


def rival(ctx: Correlator, options: list[tuple[float, Proposal, Fit]], i: int
          ) -> tuple[float, Proposal, Fit] | None:
    """The best-ranked later option that competes with option ``i`` for the same lines: its signature
    shares a line with ``i``'s, and its predicted dBIC passes and is within ``bic_threshold`` of ``i``'s.

    Two effects that put lines at the same orders (a phase-current offset and a K = 2 torque harmonic
    both give f_e and 3 f_e) can fit one record almost equally well; the ranking by a predicted
    criterion within its threshold is then no evidence for either (docs/correlation.md, "Rivals")."""
    d0, p0, _ = options[i]
    thr = ctx.s.bic_threshold
    for option in options[i + 1:]:
        d, p, _ = option
        if d > -thr or d - d0 >= thr:
            break
        if _shared(ctx, p0.signature, p.signature) and not ctx.was_rejected(p.effect.label()):
            return option
    return None


def shared_lines(sig_a, sig_b, tol_hz: float) -> list[float]:
    """Hz: the lines of ``sig_a`` that ``sig_b`` has too (within ``tol_hz``)."""
    return sorted({round(float(a), 3) for a in sig_a if any(abs(a - b) <= tol_hz for b in sig_b)})


def _shared(ctx: Correlator, sig_a, sig_b) -> list[float]:
    """Hz: the lines of ``sig_a`` that ``sig_b`` has too (within the record's line tolerance)."""
    return shared_lines(sig_a, sig_b, ctx.tol_hz)


def _reject(ctx: Correlator, acc: Accepted, reason: str) -> None:
    """Record a verified candidate as rejected (report ``rejected``; not proposed again)."""
    ctx.rejected.append({"label": acc.proposal.effect.label(), "name": acc.proposal.effect.name,
                         "values": acc.fit.values, "reason": reason,
                         "signature_hz": [float(x) for x in acc.proposal.signature]})


def against_tied(ctx: Correlator, rnd: int, verified: tuple[Accepted, Evaluation] | None
                 ) -> tuple[Accepted, Evaluation] | None:
    """A verified candidate, unless a pair refused earlier in the same round for a tie explains one of its
    lines and it does not verify better than that pair by ``bic_threshold``: it cannot be told from them
    either (a third effect on the same lines, ranked below two it cannot be told from).  Rejected then."""
    if verified is None:
        return None
    a = verified[0]
    thr = ctx.s.bic_threshold
    for t in ctx.tied:
        if t["round"] == rnd and _shared(ctx, a.proposal.signature, t["signature_hz"]) and \
                a.delta_bic > t["delta_bic"] - thr:
            label = a.proposal.effect.label()
            _reject(ctx, a, f"cannot be told from {t['label']} on this record (verified dBIC {a.delta_bic:+.1f} "
                            f"against {t['delta_bic']:+.1f}, within {thr:g})")
            ctx.say(f"round {rnd}: {label} not kept: it explains lines of {t['label']}, which it cannot be "
                    f"told from (verified dBIC {a.delta_bic:+.1f} against {t['delta_bic']:+.1f})")
            return None
    return verified


def settle_tie(ctx: Correlator, rnd: int, first: tuple[Accepted, Evaluation],
               second: tuple[Accepted, Evaluation] | None) -> tuple[Accepted, Evaluation] | None:
    """Decide between a verified candidate ``first`` (``(Accepted, Evaluation)``) and its rival, verified
    too (``second``; None: the rival failed a test and ``first`` stands).  The one whose verified dBIC
    is better by at least ``bic_threshold`` (strong evidence, as for adding it) is kept; within it, the
    record cannot tell them apart and neither is kept: both are rejected with the reason, and their
    lines stay unexplained."""
    if second is None:
        return first
    a, b = first[0], second[0]
    thr = ctx.s.bic_threshold
    la, lb = a.proposal.effect.label(), b.proposal.effect.label()
    if b.delta_bic <= a.delta_bic - thr or a.delta_bic <= b.delta_bic - thr:
        keep, drop = (second, first) if b.delta_bic < a.delta_bic else (first, second)
        k, d = keep[0], drop[0]
        ctx.say(f"round {rnd}: {k.proposal.effect.label()} kept over {d.proposal.effect.label()}, which "
                 f"explains the same lines (verified dBIC {k.delta_bic:+.1f} against {d.delta_bic:+.1f})")
        _reject(ctx, d, f"explains the same lines as {k.proposal.effect.label()}, which verified better "
                        f"(dBIC {d.delta_bic:+.1f} against {k.delta_bic:+.1f})")
        return keep
    shared = _shared(ctx, a.proposal.signature, b.proposal.signature)
    why = (f"cannot be told from {{other}} on this record: both explain the lines at {shared} Hz (verified "
           f"dBIC {a.delta_bic:+.1f} and {b.delta_bic:+.1f}, within {thr:g}); a record at another operating "
           f"point can (a joint correlation of several records)")
    for acc, other in ((a, lb), (b, la)):
        _reject(ctx, acc, why.format(other=other))
        ctx.tied.append({"round": rnd, "label": acc.proposal.effect.label(), "delta_bic": acc.delta_bic,
                         "signature_hz": list(acc.proposal.signature)})
    ctx.note(f"{la} and {lb} explain the lines at {shared} Hz equally well on this record (verified dBIC "
              f"{a.delta_bic:+.1f} and {b.delta_bic:+.1f}): neither is added, the lines stay unexplained")
    return None
