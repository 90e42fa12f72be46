"""shaper: SHAPER (Spatially Handled Arm Projectile EvadeR) in MuJoCo and MJX.

The pipeline, one module a stage:
  models/shaper.xml -> shaper.scene -> shaper.rules -> shaper.sim.{mjx,cpu}
  -> shaper.policy -> shaper.evolve -> shaper.run -> scripts/
"""

__version__ = "0.1.0"
