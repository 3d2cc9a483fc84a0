import os
import shutil
import tempfile

import jax

# The accuracy bars (1e-6 on u, 1e-9 on row violations) are float64 bars.
jax.config.update("jax_enable_x64", True)

# One XLA compilation cache for the whole run, fresh each time: the xdist workers and the
# subprocesses of the CLI and kill-and-resume tests compile the same programs, and a second compile
# of an identical program is then a cache read. A cache the user set up is used as it is.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = tempfile.mkdtemp(prefix="cbfrl-tests-xla-cache-")
    os.environ["CBFRL_TEST_CACHE_OWNER"] = str(os.getpid())  # the process that removes it
jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])


def pytest_unconfigure(config):
    if os.environ.get("CBFRL_TEST_CACHE_OWNER") == str(os.getpid()):
        shutil.rmtree(os.environ["JAX_COMPILATION_CACHE_DIR"], ignore_errors=True)
