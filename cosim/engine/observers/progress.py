"""Progress bar (tqdm on stderr), when tqdm is installed and the run asks for one."""

from __future__ import annotations


class Progress:
    """Observer: one tick per step.

    Parameters
    ----------
    total : int or None
        Number of steps, None for a variable step.
    """

    def __init__(self, total: int | None):
        self.bar = None
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="step", mininterval=0.5, desc="cosim", leave=False)
        except Exception:  # no tqdm, or no terminal it can write to: run without a bar
            self.bar = None

    def simulation_initialized(self, t0: float) -> None:
        pass

    def step_complete(self, k: int, t: float, h: float) -> None:
        self.bar.update(1)

    def steps_complete(self, n: int) -> None:
        self.bar.update(n)

    def simulation_finished(self) -> None:
        self.bar.close()
