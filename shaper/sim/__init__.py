"""Physics backends. Both run the same episodes: `episode.control_step` holds everything but
the stepping, and each backend only advances physics and writes back what it decides.

- `shaper.sim.mjx`: mjx.step under jax.lax.scan and vmap (for GPUs).
- `shaper.sim.cpu`: C MuJoCo through mujoco.batch.Batch on a thread pool (for CPUs).
"""
