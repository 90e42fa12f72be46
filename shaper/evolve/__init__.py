"""Evolution stage: the paper's GA, other strategies behind the same ask/tell, and the curriculum.

  ga.py          the GA (truncation selection, crossover, swap + uniform mutation, normalisation)
  strategies.py  the Strategy seam and evosax OpenES / CMA-ES wrappers (evosax minimises; we don't)
  curriculum.py  milestones and the plateau rule shared with the GA's mutation doubling
Scores are higher-is-better throughout.
"""

from shaper.evolve.curriculum import CurriculumConfig, CurriculumState, plateaued
from shaper.evolve.ga import GA, GAConfig, GAState
from shaper.evolve.strategies import ESConfig, Strategy, make_strategy

__all__ = [
    "GA",
    "GAConfig",
    "GAState",
    "CurriculumConfig",
    "CurriculumState",
    "plateaued",
    "ESConfig",
    "Strategy",
    "make_strategy",
]
