"""What every ``cbfrl`` command and :func:`cbfrl.train` set up in JAX: the persistent XLA
compilation cache (:func:`enable`) and XLA's one-thread schedule on CPU (:func:`one_thread_schedule`).

A run compiles its programs before its first block (seconds to a minute); with the cache, the
next process that compiles the same program (a second run of the same settings, a resumed run,
a sweep's next cell, ``cbfrl reproduce`` again) reads it from disk. The cache is JAX's own
(keyed as JAX keys it: the program, its shapes, the backend and the flags), in a folder of the
user's cache directory per machine, because its entries are native code for the CPU that built
them (XLA on CPU would run another CPU's entry after a warning). It is trusted code, so the
folder is the user's alone (mode 0700).

``CBFRL_COMPILATION_CACHE=off`` (or ``cbfrl --no-compilation-cache COMMAND …``) turns it off;
``CBFRL_COMPILATION_CACHE=/some/dir`` puts it there; a cache that JAX was already given
(``JAX_COMPILATION_CACHE_DIR``, ``jax.config``) is used as it is.
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from pathlib import Path

import jax

ENV = "CBFRL_COMPILATION_CACHE"
MAX_BYTES = 2 << 30
"""The cache's size limit: JAX evicts the least recently used entries beyond it, and with a limit
it also takes a file lock around every read and write, so parallel workers (a process pool, Ray
on one machine) never read an entry another one is writing."""
MIN_COMPILE_SECONDS = 0.2
"""Programs that compile faster than this are not written (JAX's default is 1 s, which leaves
out most of a short run's programs; reading an entry costs milliseconds)."""

_enabled: Path | None = None

SCHEDULE_FLAG = "xla_cpu_enable_concurrency_optimized_scheduler"
"""XLA's CPU scheduler that orders a program's independent kernels so that its executor can run
them on several threads at once; :func:`one_thread_schedule` turns it off."""


def one_thread_schedule() -> bool:
    """Have XLA on CPU schedule this process's programs for one thread (``XLA_FLAGS`` gets
    ``--xla_cpu_enable_concurrency_optimized_scheduler=false``), unless ``XLA_FLAGS`` already
    sets that flag: True when this call set it. XLA reads its flags when JAX starts its CPU
    backend, so the call counts only before the process's first computation (the ``cbfrl``
    commands make it first; sweeps' workers inherit it).

    A DQN update is a chain of small kernels (a minibatch of 128 through 64-64 networks and Adam);
    handed between two cores, a CartPole run's compiled program took half as long again as
    scheduled for one thread, to the same bits (docs/measurements.md). The
    kernels and their arithmetic are the same: only the order of independent ones changes."""
    flags = os.environ.get("XLA_FLAGS", "")
    if SCHEDULE_FLAG in flags:
        return False
    os.environ["XLA_FLAGS"] = f"{flags} --{SCHEDULE_FLAG}=false".strip()
    return True


def usable_cpus() -> int:
    """The CPUs this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def machine() -> str:
    """What the cache entries depend on besides JAX's key: the CPU's instruction set and the
    versions of JAX and its compiler."""
    parts = [platform.machine(), platform.system(), jax.__version__]
    try:
        import jaxlib

        parts.append(jaxlib.__version__)
    except (ImportError, AttributeError):
        pass
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith(("flags", "Features"))), "")
        parts.append(" ".join(sorted(flags.split(":", 1)[-1].split())))
    except OSError:
        parts.append(platform.processor())
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def default_dir() -> Path:
    """``$XDG_CACHE_HOME/cbfrl/xla/<machine>`` (``~/.cache`` without it; the platform's user
    cache folder on macOS and Windows)."""
    if sys.platform == "darwin":
        root = Path.home() / "Library" / "Caches"
    elif os.name == "nt":
        root = Path(os.environ.get("LOCALAPPDATA", Path.home() / "AppData" / "Local"))
    else:
        root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return root / "cbfrl" / "xla" / machine()


def enable() -> Path | None:
    """Turn the cache on for this process (once; safe to call again): its folder, or None when it
    is off or JAX already has a cache of someone else's."""
    global _enabled
    setting = os.environ.get(ENV, "").strip()
    if setting.lower() in ("off", "0", "false", "no"):
        return None
    if _enabled is not None:
        return _enabled
    if jax.config.jax_compilation_cache_dir or os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return None  # the user's (or the test suite's) cache, as they set it
    path = Path(setting).expanduser() if setting else default_dir()
    try:
        path.mkdir(parents=True, exist_ok=True, mode=0o700)
    except OSError:
        return None  # a read-only home: compile as without a cache
    from jax.experimental.compilation_cache import compilation_cache

    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_SECONDS)
    jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    # JAX reads the setting at its first compilation: one before this call found no cache
    compilation_cache.reset_cache()
    _enabled = path
    return path
