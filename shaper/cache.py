"""JAX's persistent compilation cache, on by default for the scripts.

A second run with the same shapes loads compiled programs from disk instead of compiling
them again. JAX_COMPILATION_CACHE_DIR overrides the place; SHAPER_NO_CACHE=1 turns it off."""

from __future__ import annotations

import os


def enable_compilation_cache(path: str | None = None) -> str | None:
    import jax
    if os.environ.get("SHAPER_NO_CACHE"):
        return None
    path = os.path.expanduser(path or os.environ.get("JAX_COMPILATION_CACHE_DIR")
                              or "~/.cache/shaper/jax")
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    return path
