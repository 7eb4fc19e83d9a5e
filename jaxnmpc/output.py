"""Atomic file output: a half-written file never replaces a good one.

JSON is strict (RFC 8259): NaN and Infinity are refused, not written, so a producer that lets
one through fails loudly instead of writing a file other tools cannot read; a missing value is
None (null in JSON, an empty cell in CSV). Files get the permissions of any file the user
creates (0o666 less the umask), not mkstemp's private 0o600.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
import threading
from pathlib import Path

__all__ = ["write_csv", "write_json"]

_UMASK_LOCK = threading.Lock()


def _umask() -> int:
    """The process's umask, read without changing it where the OS allows (Linux), else by
    setting and restoring it under a lock."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    with _UMASK_LOCK:
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "w", newline="") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _plain(x):
    """NumPy scalars and arrays as Python numbers and lists (then checked like any float)."""
    if hasattr(x, "tolist"):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def write_json(path: Path, data) -> None:
    """Strict JSON: ValueError (naming the file) for a NaN or an infinity anywhere in `data`."""
    path = Path(path)
    try:
        text = json.dumps(data, indent=2, default=_plain, allow_nan=False)
    except ValueError as e:
        raise ValueError(f"{path}: {e} (a producer let a non-finite number through)") from None
    _atomic(path, lambda f: f.write(text))


def write_csv(path: Path, rows: list[dict]) -> None:
    """One row per dict; the columns are every key, in first-seen order; None is an empty
    cell."""
    names = list(dict.fromkeys(k for r in rows for k in r))

    def write(f):
        w = csv.DictWriter(f, names)
        w.writeheader()
        w.writerows(rows)

    _atomic(Path(path), write)
