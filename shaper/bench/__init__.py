"""Measuring the simulation's throughput (scripts/bench.py is the command line): the cpu backend
against its open-loop ceiling, MJX's bare step and episodes, and a training preset's episodes
and generation side by side.

  choices.py    the names and sizes the flags choose from (loaded without MuJoCo or JAX)
  common.py     the settings of a bench, the machine it ran on, the agents and the timing rule
  cpu.py        the cpu backend's episodes, loop by loop, and the open-loop ceiling beside them
  mjx.py        MJX: the bare step (and scene variants), episodes, memory, profiles
  training.py   an evolve.py preset's episodes and whole generation at its own size
  report.py     the summary of the cpu studies, the printed table and the JSON file
  solver.py     MJX's Newton iterations counted by solver setting (scripts/bench_solver.py)
  contact.py    the links' contact test alone on planar placements (scripts/bench_contact.py)

A "step" is one control step (1/120 s) of one simulation; each is `substeps` physics steps.
Throughputs are summed over every simulation running at once: steps_per_second = simulations
x control steps / wall seconds. Each record is a dict, as the JSON file holds it
(BENCHMARKS.md quotes its keys).
"""
