"""Run one of a benchmark's own timings in a fresh Python process on a given compilation cache,
so that "cold" (an empty cache: the run compiles and fills it) and "warm" (the next process: the
programs read back) are what a user's first and second ``cbfrl`` command see."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile

from cbfrl import cache


def fresh_cache() -> str:
    """A new, empty cache folder for one round of a benchmark."""
    return tempfile.mkdtemp(prefix="cbfrl-bench-xla-")


def run(script: str, args: list[str], cache_dir: str) -> list:
    """``python SCRIPT ARGS`` with the compilation cache at ``cache_dir``; the JSON list on the
    last line of its output."""
    env = {**os.environ, cache.ENV: cache_dir}
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # the child must use the folder given
    done = subprocess.run([sys.executable, script, *args], capture_output=True, text=True, env=env)
    if done.returncode:
        raise RuntimeError(f"{script} {' '.join(args)} failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def enable_in_child() -> None:
    """In the child process: set JAX up as a ``cbfrl`` command does (XLA's one-thread schedule,
    the cache at the folder the parent gave)."""
    cache.one_thread_schedule()
    if not cache.enable():
        raise SystemExit(f"no compilation cache: set {cache.ENV} to a folder (and unset JAX_COMPILATION_CACHE_DIR)")
