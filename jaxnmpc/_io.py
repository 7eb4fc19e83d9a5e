"""Atomic file output: a half-written file never replaces a good one."""

from __future__ import annotations

import csv
import json
import os
import tempfile
from pathlib import Path


def _atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as f:
            write(f)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_json(path: Path, data) -> None:
    _atomic(Path(path), lambda f: json.dump(data, f, indent=2, default=float))


def write_csv(path: Path, rows: list[dict]) -> None:
    """One row per dict; the columns are every key, in first-seen order."""
    names = list(dict.fromkeys(k for r in rows for k in r))

    def write(f):
        w = csv.DictWriter(f, names)
        w.writeheader()
        w.writerows(rows)

    _atomic(Path(path), write)
