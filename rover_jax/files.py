"""Files the commands read and write.

JSON inputs (a fit, gains, a sensor set) are read by `read_json`, whose errors are one line
naming the option and the file.

Files the commands write (logs, sidecars, JSON results) get the permissions of any file
the user creates: 0o666 less the process umask.

They are written to a temporary file and renamed into place, so that an interrupted write
never leaves a complete-looking file; `tempfile.mkstemp` creates that temporary file 0o600
(private, as befits a secret), and the rename would carry the mode over, so a log came out
unreadable to the group that could read its figures.
"""

from __future__ import annotations

import json
import os

from .errors import UsageError

__all__ = ["ordinary_mode", "make_ordinary", "read_json"]


def read_json(path: str, what: str):
    """The JSON value in `path`; UsageError "WHAT: <why>" (one line) where the file cannot be
    read or is not JSON. what names the input, e.g. "--from-fit fit.json"."""
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except OSError as err:
        raise UsageError(f"{what}: {err.strerror}") from None
    except json.JSONDecodeError as err:
        raise UsageError(f"{what}: not JSON ({err.msg}, line {err.lineno})") from None
    except UnicodeDecodeError:
        raise UsageError(f"{what}: not JSON (not UTF-8 text)") from None


def _umask() -> int:
    # /proc says it without changing it; os.umask can only read by setting, and a file
    # another thread created in between would get the wrong mode.
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def ordinary_mode() -> int:
    """The mode `open(path, "w")` gives a new file: 0o666 less the umask."""
    return 0o666 & ~_umask()


def make_ordinary(path: str) -> None:
    """Give `path` (a temporary file about to be renamed into place) the ordinary mode."""
    os.chmod(path, ordinary_mode())
