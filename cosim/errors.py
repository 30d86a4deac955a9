"""Exceptions of the platform.

``InputError`` is bad input from a user (scenario, record, FMU archive): the CLI prints it
as one ``error: ...`` line and exits with status 2.  ``UnitFailure`` is a unit that failed at
run time (FMI error status, exception in doStep, NaN/Inf output): the run stops, what was
recorded is kept, and the CLI exits with status 1.
"""

from __future__ import annotations


class CosimError(Exception):
    """Base class of the platform's errors."""


class InputError(CosimError):
    """Bad user input; the message names the file, line, unit or variable."""

    def __init__(self, message: str, file: str | None = None, line: int | None = None):
        self.file = file
        self.line = line
        where = ""
        if file is not None:
            where = f"{file}:{line}: " if line is not None else f"{file}: "
        super().__init__(where + message)


class UnitFailure(CosimError):
    """A unit failed during the run."""

    def __init__(self, unit: str, time: float, message: str, variable: str | None = None):
        self.unit = unit
        self.time = time
        self.variable = variable
        var = f" variable {variable!r}" if variable else ""
        super().__init__(f"unit {unit!r}{var} at t = {time:.6g} s: {message}")


class UnitRefused(UnitFailure, InputError):
    """A unit that failed while it was set up and initialised (before the first step): it refused
    its parameters or start values, which are the user's input.  The CLI prints the unit's own
    words and exits with status 2 (an :class:`InputError`); it is still a :class:`UnitFailure`."""

    def __init__(self, failure: UnitFailure, file: str | None = None):
        UnitFailure.__init__(self, failure.unit, failure.time, str(failure).split(": ", 1)[-1], failure.variable)
        self.file = file
        self.line = None
        prefix = f"{file}: " if file else ""
        self.args = (f"{prefix}{failure} (the unit refused its parameters or start values; check the values "
                     f"set for unit {failure.unit!r})",)


class Terminated(KeyboardInterrupt):
    """SIGTERM (what ``timeout``, ``kill`` and batch schedulers send), handled like Ctrl-C: the run
    stops between two steps, every unit is freed, what was recorded is kept and marked incomplete,
    temporary folders are removed; the CLI exits with status 143 (128 + 15)."""
