"""The persistent compilation cache: off on the CPU, on where JAX runs on a GPU."""

import jax
import pytest

from shaper import cache

OPTIONS = ("jax_enable_compilation_cache", "jax_compilation_cache_dir",
           "jax_persistent_cache_min_compile_time_secs", "jax_persistent_cache_min_entry_size_bytes")


@pytest.fixture
def jax_options():
    """JAX's cache options as they were before the test, put back after it."""
    before = {name: getattr(jax.config, name) for name in OPTIONS}
    yield
    for name, value in before.items():
        jax.config.update(name, value)


def test_off_on_the_cpu_on_elsewhere(jax_options, monkeypatch, tmp_path):
    monkeypatch.delenv("SHAPER_NO_CACHE", raising=False)
    monkeypatch.delenv("SHAPER_CACHE", raising=False)   # the suite's own (conftest.py)
    assert jax.default_backend() == "cpu"
    assert cache.enable_compilation_cache(str(tmp_path)) is None
    assert jax.config.jax_enable_compilation_cache is False
    monkeypatch.setenv("SHAPER_CACHE", "1")
    assert cache.enable_compilation_cache(str(tmp_path)) == str(tmp_path)
    assert jax.config.jax_enable_compilation_cache is True
    monkeypatch.delenv("SHAPER_CACHE")
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert cache.enable_compilation_cache(str(tmp_path)) == str(tmp_path)
    assert jax.config.jax_enable_compilation_cache is True
    assert jax.config.jax_compilation_cache_dir == str(tmp_path)
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 1.0
    cache.enable_compilation_cache(str(tmp_path), every_compile=True)
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "env"))
    assert cache.enable_compilation_cache() == str(tmp_path / "env")
    monkeypatch.setenv("SHAPER_NO_CACHE", "1")
    assert cache.enable_compilation_cache() is None
    assert jax.config.jax_enable_compilation_cache is False
