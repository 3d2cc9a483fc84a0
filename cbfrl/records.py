"""Run records on disk: JSON and CSV with a format version, written atomically (never pickle)."""

from __future__ import annotations

import contextlib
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


# ----------------------------------------------------------------------------------------------
# a run directory's rows and its lock


def read_rows(path: Path) -> list[dict]:
    """The complete rows of a ``metrics.jsonl`` (a torn last line, from a kill mid-write, is dropped)."""
    if not path.exists():
        return []
    rows = []
    for line in path.read_text().split("\n"):
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            break
    return rows


def append_row(path: Path, row: dict) -> None:
    """Append one row to a ``metrics.jsonl``, on disk before it returns (flushed and synced)."""
    with open(path, "a") as f:
        f.write(json.dumps(row, allow_nan=False) + "\n")
        f.flush()
        os.fsync(f.fileno())


class RunInUse(ValueError):
    """Another process holds the run directory (it is training it now)."""


@contextlib.contextmanager
def held(d: Path):
    """Hold run directory ``d`` for this process while the body runs: an exclusive ``flock`` on
    ``d/.lock`` (released when the process ends, however it ends). Two processes running one run
    directory would append the same blocks twice to ``metrics.jsonl``; the second is refused. No
    lock where ``fcntl`` is missing (Windows)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    d.mkdir(parents=True, exist_ok=True)
    with open(d / ".lock", "a+") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            who = f.read().strip() or "another process"
            raise RunInUse(f"{d} is being run by {who}; wait for it, or stop it first") from None
        f.seek(0)
        f.truncate()
        f.write(f"process {os.getpid()}")
        f.flush()
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)
