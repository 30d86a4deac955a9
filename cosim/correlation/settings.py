"""What a correlation is asked to do (:class:`Settings`, the ``cosim correlate`` options) and what it
reports as it goes (:class:`Progress`, one per phase of the loop)."""

from __future__ import annotations

from dataclasses import dataclass, field

from cosim.correlation.effects import BearingGeometry


@dataclass
class Settings:
    """Settings of a correlation (``cosim correlate`` options).

    Attributes
    ----------
    alpha : family-wise false-alarm probability of the line detection.
    bic_threshold : BIC drop a candidate must give (6: strong evidence).
    f_min, f_max : Hz, comparison band (capped at 0.4 fs: the facility's anti-alias filter).
    fit_window : s of the record the fit uses (0: two thirds); at least a third is held out.
    max_rounds : effects added at most.
    workers : parallel model runs (local worker processes).
    scheduler : ``tcp://HOST:PORT`` of a dask.distributed scheduler for the model runs (None: local).
    held_out_ratio : share of its fit-window improvement a candidate must show on the held-out part.
    min_phase_coherence : coherence across segments of a locked effect's residual lines.
    bearing : wave-generator bearing geometry (orders a bearing ripple may take).
    identify : identify the hardware's nominal parameters (:mod:`.identify`) before the effect search.
    prefetch : with parallel workers, make runs whose parameters are known before the run they would wait
        for beside it: the identification's sensitivity runs beside the baseline run, the joint refit's
        beside a candidate's verification run (wasted if it is rejected); False: one after the other (the
        loop's results are the same, bit for bit).
    """

    alpha: float = 0.01
    bic_threshold: float = 6.0
    f_min: float = 0.2
    f_max: float = 500.0
    fit_window: float = 8.0
    max_rounds: int = 5
    max_lines: int = 40
    workers: int = 2
    scheduler: str | None = None
    line_tol_bins: float = 1.5
    held_out_ratio: float = 0.5
    min_phase_coherence: float = 0.8
    max_verified: int = 6
    bearing: BearingGeometry = field(default_factory=BearingGeometry)
    identify: bool = True
    prefetch: bool = True


@dataclass(frozen=True)
class Progress:
    """A phase of the loop is done (what :attr:`Correlator.progress` is given).

    Attributes
    ----------
    phase : ``"baseline"``, ``"identification"``, ``"transfer error"`` or ``"round N"``.
    runs : model runs so far.
    elapsed_s : s since the loop was set up.
    best_dbic : most negative verified dBIC of a change kept so far (hardware identification or
        effect), None while nothing was kept.
    best_label : what gave ``best_dbic``.
    detail : what the phase did, one line.
    """

    phase: str
    runs: int
    elapsed_s: float
    best_dbic: float | None
    best_label: str | None
    detail: str

    def line(self) -> str:
        """``correlate: round 2 done, 37 model runs, 51 s; best dBIC so far -45.1 (label): detail``."""
        best = (f"best dBIC so far {self.best_dbic:+.1f} ({self.best_label})" if self.best_dbic is not None
                else "nothing kept yet")
        return (f"correlate: {self.phase} done, {self.runs} model runs, {self.elapsed_s:.0f} s; {best}"
                + (f": {self.detail}" if self.detail else ""))
