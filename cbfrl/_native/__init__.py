"""The projection's C++ kernel (``gi.cc``), compiled on first use: batches through XLA's FFI,
single problems and float64 numpy batches from the host through ctypes (:func:`one`, :func:`batch`).

``available()`` builds the shared library once per machine into a cache directory
(``$CBFRL_CACHE_DIR``, else ``$XDG_CACHE_HOME/cbfrl`` or ``~/.cache/cbfrl``), keyed by the source,
the compiler, its flags, the jaxlib version and the contents of its FFI headers (not their folder,
so one build serves every virtual environment of the machine), and registers its handlers for the CPU. Without a
C++ compiler (or with ``CBFRL_NATIVE=0``) it returns False and :mod:`cbfrl.projection` uses its
pure-JAX solver, which computes the same points (exact too, and slower on CPU).

Where the host has the x86-64-v3 instruction set (AVX2, FMA, BMI2: most x86 CPUs since 2015) the
library is compiled for it, which lets the kernel solve four float64 problems (eight float32) in
the lanes of one vector; the flag is part of the key, so a machine without those instructions
builds its own library from the same cache directory. ``-ffp-contract=off`` in every build: no
multiply and add fused into one rounding, so every build computes the same bits.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import threading
import warnings
from pathlib import Path

import jax

SOURCE = Path(__file__).with_name("gi.cc")
HEADERS = (Path(__file__).with_name("gi_solve.h"),)
"""What ``gi.cc`` includes from its own folder (part of the build's cache key)."""
FLAGS = ("-O3", "-std=c++17", "-shared", "-fPIC", "-pthread", "-ffp-contract=off")
# the x86-64-v3 level (GCC ≥ 11, Clang ≥ 12) where the compiler finds all of it on the host
V3 = "-march=x86-64-v3"
_V3_MACROS = ("__AVX__", "__AVX2__", "__BMI__", "__BMI2__", "__F16C__", "__FMA__", "__LZCNT__", "__MOVBE__")
# FFI target of each dtype, and the symbol that implements it
TARGETS = {"float64": ("cbfrl_project_f64", "CbfrlProjectF64"), "float32": ("cbfrl_project_f32", "CbfrlProjectF32")}

_state: bool | None = None  # None: not tried yet
_one = None  # the single-problem entry point, a ctypes function, once loaded
_batch = None  # the host batch entry point
_takeovers = None  # the tests' hook into the batch schedule
_lock = threading.Lock()  # one build and registration per process, whatever the threads


def available() -> bool:
    """True when the kernel is built and registered (tried once per process)."""
    global _state
    with _lock:
        if _state is None:
            _state = _load()
        return _state


def one():
    """The kernel's single-problem entry ``CbfrlProjectOne(in, m, d, out) → int`` as a ctypes
    function, or None where the kernel is unavailable."""
    return _one if available() else None


def batch():
    """The kernel's host batch entry ``CbfrlProjectBatch(factors, B, m, d, boxed, u0, lo, hi, b, A,
    threads, u, correction, violation, active, infeasible) → int`` as a ctypes function, or None
    where the kernel is unavailable."""
    return _batch if available() else None


def takeovers(stall_us: int) -> int:
    """For the tests: from now on every helper thread of a batch pauses ``stall_us`` µs before
    each chunk's solve (0: no pause), as one descheduled by other processes would; returns how many
    chunks the calling threads have solved in a helper's place so far in this process."""
    if not available():
        raise RuntimeError("the C++ projection kernel is unavailable")
    if not (isinstance(stall_us, int) and stall_us >= 0):
        raise ValueError(f"stall_us must be an int ≥ 0, got {stall_us!r}")
    return int(_takeovers(stall_us))


def cache_dir() -> Path:
    root = os.environ.get("CBFRL_CACHE_DIR")
    if not root:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "cbfrl")
    return Path(root)


def _load() -> bool:
    if os.environ.get("CBFRL_NATIVE", "1") == "0":
        return False
    try:
        lib = ctypes.cdll.LoadLibrary(str(build()))
        for target, symbol in TARGETS.values():
            jax.ffi.register_ffi_target(target, jax.ffi.pycapsule(getattr(lib, symbol)), platform="cpu")
        global _one, _batch, _takeovers
        _one = lib.CbfrlProjectOne
        _one.argtypes = (ctypes.c_void_p, ctypes.c_int, ctypes.c_int, ctypes.c_void_p)
        _one.restype = ctypes.c_int
        _batch = lib.CbfrlProjectBatch
        _batch.argtypes = (ctypes.c_void_p, ctypes.c_int64, ctypes.c_int, ctypes.c_int, ctypes.c_int)
        _batch.argtypes += (ctypes.c_void_p,) * 5 + (ctypes.c_int,) + (ctypes.c_void_p,) * 5
        _batch.restype = ctypes.c_int
        _takeovers = lib.CbfrlTakeovers
        _takeovers.argtypes, _takeovers.restype = (ctypes.c_int,), ctypes.c_int64
    except (OSError, RuntimeError, subprocess.SubprocessError, AttributeError) as err:
        warnings.warn(
            f"cbfrl: the C++ projection kernel is unavailable ({err}); using the pure-JAX solver "
            "(the same points, slower on CPU). Set CBFRL_NATIVE=0 to skip the kernel.",
            RuntimeWarning,
            stacklevel=2,
        )
        return False
    return True


def build() -> Path:
    """The compiled library's path, compiling it first if the cache lacks it (atomically: a
    temporary file renamed into place, under a lock so parallel processes compile once)."""
    cxx = compiler()
    if cxx is None:
        raise RuntimeError("no C++ compiler found (set CXX)")
    include = jax.ffi.include_dir()
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True, check=True, timeout=60).stdout
    import jaxlib

    flags = (*FLAGS, V3) if host_has_v3(cxx) else FLAGS
    # the FFI headers' contents, not their folder: every virtual environment (or clone) with the
    # same jaxlib reads the one library instead of compiling its own
    key = hashlib.sha256(
        "\0".join(
            [
                SOURCE.read_text(),
                *(h.read_text() for h in HEADERS),
                version,
                " ".join(flags),
                jaxlib.__version__,
                headers_digest(include),
            ]
        ).encode()
    ).hexdigest()[:16]
    cache = cache_dir()
    cache.mkdir(parents=True, exist_ok=True)
    lib = cache / f"cbfrl_gi_{key}.so"
    if lib.exists():
        return lib
    with open(cache / f"cbfrl_gi_{key}.lock", "w") as lock:
        try:
            import fcntl

            fcntl.flock(lock, fcntl.LOCK_EX)
        except ImportError:  # no fcntl (Windows): parallel builds each write their own temp file
            pass
        if lib.exists():
            return lib
        print("cbfrl: compiling the projection kernel (once per machine, about 30 s)", file=sys.stderr, flush=True)
        tmp = cache / f".cbfrl_gi_{key}.{os.getpid()}.so"
        proc = subprocess.run(
            [cxx, *flags, f"-I{include}", str(SOURCE), "-o", str(tmp)], capture_output=True, text=True, timeout=600
        )
        if proc.returncode != 0:
            tmp.unlink(missing_ok=True)
            raise RuntimeError(f"{cxx} failed: {proc.stderr[-2000:]}")
        os.replace(tmp, lib)
    return lib


def headers_digest(include: str | Path) -> str:
    """A digest of the headers under ``include`` (their paths relative to it and their bytes)."""
    root, h = Path(include), hashlib.sha256()
    for path in sorted(root.rglob("*.h")):
        h.update(path.relative_to(root).as_posix().encode() + b"\0" + path.read_bytes())
    return h.hexdigest()


def compiler() -> str | None:
    """The C++ compiler: ``$CXX``, else the first of c++, g++, clang++ on the PATH."""
    return os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++") or shutil.which("clang++")


def host_has_v3(cxx: str) -> bool:
    """True when ``cxx -march=native`` defines every macro of x86-64-v3 and accepts ``-march=x86-64-v3``
    (False on other architectures, or when the compiler cannot tell)."""
    try:
        native = subprocess.run(
            [cxx, "-march=native", "-dM", "-E", "-x", "c++", "-"], input="", capture_output=True, text=True, timeout=60
        )
        named = subprocess.run(
            [cxx, V3, "-dM", "-E", "-x", "c++", "-"], input="", capture_output=True, text=True, timeout=60
        )
    except (OSError, subprocess.SubprocessError):
        return False
    if native.returncode != 0 or named.returncode != 0:
        return False
    defined = {line.split()[1] for line in native.stdout.splitlines() if line.startswith("#define ")}
    return all(macro in defined for macro in _V3_MACROS)
