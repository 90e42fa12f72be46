"""JAX's persistent compilation cache: on by default for the scripts where JAX runs on a GPU.

A second run with the same shapes loads compiled programs from disk instead of compiling them
again (an MJX episode program: about 14 s on an H100). JAX_COMPILATION_CACHE_DIR overrides the
place; SHAPER_NO_CACHE=1 turns it off.

On the CPU it stays off unless SHAPER_CACHE=1: the cpu backend's programs compile in seconds,
so one run gains little and pays a write and a read of every program. The test suite turns it
on (tests/conftest.py): its many short processes compile the same programs again and again."""

from __future__ import annotations

import os

DEFAULT_DIR = "~/.cache/shaper/jax"


def enable_compilation_cache(path: str | None = None, every_compile: bool = False) -> str | None:
    """Turns the cache on where JAX's default backend is not the CPU (or SHAPER_CACHE is set);
    returns its directory (`path`, else $JAX_COMPILATION_CACHE_DIR, else DEFAULT_DIR), or None
    where it stays off (the CPU, or SHAPER_NO_CACHE set). every_compile: store every program,
    not only those that took a second or more to compile (benchmarks of cached compiles)."""
    import jax
    on_cpu = jax.default_backend() == "cpu" and not os.environ.get("SHAPER_CACHE")
    if os.environ.get("SHAPER_NO_CACHE") or on_cpu:
        jax.config.update("jax_enable_compilation_cache", False)
        return None
    path = os.path.expanduser(path or os.environ.get("JAX_COMPILATION_CACHE_DIR") or DEFAULT_DIR)
    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0 if every_compile else 1.0)
    if every_compile:
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
