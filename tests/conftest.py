import os

# Rendering tests use EGL where it works; set before mujoco is imported anywhere.
os.environ.setdefault("MUJOCO_GL", "egl")
# Reuse compiled XLA programs across test runs (MJX compiles are slow on a CPU).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/shaper/jax"))
