"""Helpers for the tests that stop a training process mid-run, and for the worker processes."""

import signal
import subprocess
import time
from pathlib import Path


def _wait_for_rows(proc: subprocess.Popen, rows: Path, n: int, timeout: float) -> None:
    """Wait until ``rows`` (a metrics.jsonl) has ``n`` lines; fail if ``proc`` ends first."""
    deadline = time.monotonic() + timeout
    while not (rows.exists() and len(rows.read_text().splitlines()) >= n):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.01)


def kill_after_rows(proc: subprocess.Popen, rows: Path, n: int, timeout: float = 300) -> None:
    """SIGKILL ``proc`` once ``rows`` has ``n`` lines."""
    _wait_for_rows(proc, rows, n, timeout)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL


def interrupt_after_rows(proc: subprocess.Popen, rows: Path, n: int, timeout: float = 300) -> None:
    """SIGINT (Ctrl-C) ``proc`` once ``rows`` has ``n`` lines."""
    _wait_for_rows(proc, rows, n, timeout)
    proc.send_signal(signal.SIGINT)


def engine_threads(_) -> int:
    """In a worker process: the threads its MuJoCo envs would step in."""
    from cbfrl.envs import locomotion

    return locomotion.default_threads()
