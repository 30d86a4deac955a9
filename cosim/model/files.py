"""Reading the user's text files (scenario, parameter set, requirement mask, DoE, sidecar), bounded.

A size check on ``st_size`` trusts the file system: ``/dev/zero``, a FIFO or ``/proc`` files
report 0 bytes and then read without end (6 GB of memory in 16 s).  These readers stop at the
limit by counting the bytes they read, and refuse anything that is not a regular file.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from cosim.errors import InputError

MAX_TEXT_BYTES = 16 * 1024 * 1024  # a scenario, parameter set or mask is a few kB


def read_text_bounded(path: str | Path, what: str = "file", limit: int = MAX_TEXT_BYTES,
                      encoding: str = "utf-8-sig") -> str:
    """The text of a regular file of at most ``limit`` bytes (counted as read).

    Raises
    ------
    InputError
        Naming the file: not found, not a regular file (device, FIFO, folder), larger than the
        limit, unreadable or not text in ``encoding``.
    """
    path = Path(path)
    try:
        # non-blocking open: a FIFO would otherwise wait here for a writer before it can be refused
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        with os.fdopen(fd, "rb") as fh:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise InputError(f"{what} is not a regular file (a device, FIFO or socket)", file=str(path))
            data = fh.read(limit + 1)
    except FileNotFoundError:
        raise InputError(f"{what} not found", file=str(path)) from None
    except IsADirectoryError:
        raise InputError(f"{what} is a folder, not a file", file=str(path)) from None
    except OSError as exc:
        raise InputError(f"cannot read the {what}: {exc.strerror or exc}", file=str(path)) from None
    if len(data) > limit:
        raise InputError(f"{what} is larger than {limit} bytes", file=str(path))
    try:
        return data.decode(encoding)
    except UnicodeDecodeError as exc:
        raise InputError(f"{what} is not a UTF-8 text file: {exc.reason} at byte {exc.start}", file=str(path)) from None
