import gc
import os

import pytest

# Rendering tests use EGL where it works; set before mujoco is imported anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")
# No persistent compilation cache on the CPU (shaper/cache.py says why): a directory named
# here would make JAX write and read one in this process and in every script the tests start.
os.environ.pop("JAX_COMPILATION_CACHE_DIR", None)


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
