"""Run records on disk: JSON and CSV with a format version, written atomically (never pickle)."""

from __future__ import annotations

import csv
import io
import json
import os
import platform
import tempfile
from collections.abc import Iterable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

RECORD_FORMAT = "cbfrl.run-record"
RECORD_VERSION = 1


def versions() -> dict[str, str]:
    """Versions of Python and the packages a result depends on."""
    out = {"python": platform.python_version()}
    for name in ("cbfrl", "jax", "jaxlib", "optax", "numpy", "gymnasium"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()
"""The mode an ordinary ``open`` would give a new file under the process's umask (read when
cbfrl is imported: setting the umask to read it is not thread-safe)."""


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename, so a
    reader (or an interrupted run) never sees a partial file. The file gets the mode of an
    ordinary new file (the temporary one would be private to the user)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, _FILE_MODE)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_record(path: Path, experiment: str, body: dict[str, Any]) -> None:
    """A JSON run record: ``{"format", "version", "experiment", "versions", ...body}``."""
    record = {
        "format": RECORD_FORMAT,
        "version": RECORD_VERSION,
        "experiment": experiment,
        "versions": versions(),
        **body,
    }
    write_atomic(Path(path), (json.dumps(record, indent=1, allow_nan=False) + "\n").encode())


def read_record(path: Path) -> dict[str, Any]:
    """Read a run record written by :func:`write_record`, checking its format and version."""
    record = json.loads(Path(path).read_text())
    if not isinstance(record, dict) or record.get("format") != RECORD_FORMAT:
        raise ValueError(f"{path} is not a cbfrl run record")
    if record.get("version") != RECORD_VERSION:
        raise ValueError(f"{path} has record version {record.get('version')}, this cbfrl reads {RECORD_VERSION}")
    return record


def write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """A CSV table, written atomically."""
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(header)
    writer.writerows(rows)
    write_atomic(Path(path), buf.getvalue().encode())
