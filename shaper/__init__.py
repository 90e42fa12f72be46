"""shaper: SHAPER (Spatially Handled Arm Projectile EvadeR) in MuJoCo and MJX.

The pipeline, one module a stage:
  models/shaper.xml -> shaper.scene -> shaper.rules -> shaper.sim.{mjx,cpu}
  -> shaper.policy -> shaper.evolve -> shaper.settings -> shaper.rundir, shaper.sweeps
  -> shaper.training -> scripts/
"""

__version__ = "0.1.0"

import jax as _jax

# Run CPU computations inline rather than through JAX's dispatch thread. The cpu backend calls
# a jitted rules step of a fraction of a millisecond after every control step, and the GA's
# ask and tell are as small: the thread hand-off costs more than it overlaps (paper preset,
# 16 simulations: 1.35-1.5x the control steps per second; BENCHMARKS.md). It takes effect
# only if JAX's CPU client does not exist yet, so import shaper before computing with JAX.
_jax.config.update("jax_cpu_enable_async_dispatch", False)
