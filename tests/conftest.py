import atexit
import gc
import os
import shutil
import tempfile

import pytest

# Rendering tests use EGL where it works; set before mujoco is imported anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")
# One persistent compilation cache for the whole session, in a fresh directory (never a
# user's): this process, pytest-xdist's workers and every script the tests start share it, so
# a program the suite compiles again (the same small run in many evolve.py processes) loads
# from disk. Measured on 2 cores: one such evolve.py process 26 s, 18 s from the cache.
if "SHAPER_TEST_CACHE" not in os.environ:   # the first process (xdist's workers inherit it)
    os.environ["SHAPER_TEST_CACHE"] = tempfile.mkdtemp(prefix="shaper-test-jax-cache-")
    atexit.register(shutil.rmtree, os.environ["SHAPER_TEST_CACHE"], ignore_errors=True)
os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["SHAPER_TEST_CACHE"]
os.environ["SHAPER_CACHE"] = "1"
os.environ.pop("SHAPER_NO_CACHE", None)
from shaper.cache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Frees the programs JAX compiled for a test file once it is done. Each compiled CPU
    program holds memory mappings of its own, and the suite compiles hundreds of them: kept
    all at once they pass Linux's default limit of 65,530 mappings a process
    (vm.max_map_count), and XLA then crashes the process (SIGSEGV) wherever it next maps
    memory: compiling, serializing or loading a program."""
    yield
    import jax
    jax.clear_caches()
    gc.collect()
