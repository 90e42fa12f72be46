"""The names and sizes a bench chooses from (scripts/bench.py's flags), apart from the modules
that measure them, so that the flags parse without loading MuJoCo or JAX."""

# cpu backend: agents (one episode each), the loops, the open-loop paths, the extra studies at
# the largest population (arrow only against all five shapes; substeps 1, 2, 4).
CPU_POPULATIONS = (16, 64, 256)
CEILING_PATHS = ("batch.step", "batch.rollout", "rollout", "native")
LOOPS = ("native", "batch")
STUDIES = ("shapes", "substeps")
STUDY_SUBSTEPS = (1, 2, 4)
STUDY_SHAPES = ("arrow",)

# MJX: simulations per call by default, on a CPU and on a GPU.
MJX_SIZES_CPU = (16, 64, 256)
MJX_SIZES_GPU = (1024, 4096, 16384, 65536)
# Kinds of MJX run. bare: mjx.step alone (one shape's model); bare_picked: the same with every
# simulation picking its shape's mesh each control step, as episodes do; bare_picked_own: that with
# MJX's own capsule-mesh contact in place of the mend (what picking costs each); bare_flight: the
# picked step from the episodes' own start states (each polygon launched from its cannon, as an
# episode's first flight) with the touch sensors read every control step: the same physics work
# as an episode's but no rules, policy or relaunch (the other bare kinds' polygon falls from its
# XML place, which makes fewer contacts and solver iterations, and they never read the sensors,
# so XLA drops them); episode: MjxBackend.run;
# episode_one_shape: episodes of a one-shape scene (no pick); episode_no_physics: episodes with
# mjx.step left out (what the policy and the rules' per-step checks cost alone: with no physics
# the polygon never lands, so nothing is launched after each simulation's first). (A still arm's
# episodes are no measure of the physics: what no agent changes, vmap computes once.)
MJX_KINDS = ("bare", "bare_picked", "bare_picked_own", "bare_flight", "episode",
             "episode_one_shape", "episode_no_physics")
BARE_KINDS = ("bare", "bare_picked", "bare_picked_own", "bare_flight")
# Variants of the physics settings alone (physics_variant): Newton 8/8, and the physics before
# 2026-12-21 (scene.PHYSICS_BEFORE: Newton 4/4, the servos' full gains, a 1/240 s physics
# step; timed over as many physics steps as the scene's, so rates per physics step compare).
PHYSICS_VARIANTS = ("newton8", "before")
# Variants of the scene for the bare MJX step, each one choice of the scene undone (or a
# further one taken), to measure what each choice is worth side by side: walls as 0.5 m boxes
# instead of planes, the goal box's sides as boxes instead of capsules, the PHYSICS_VARIANTS,
# MJX's max_geom_pairs 2, MJX's own capsule-mesh contact in place of the mend
# (shaper.sim.collision: what the mend costs), and no contacts at all (the ceiling of
# everything but contacts).
MJX_VARIANTS = ("as_is", "box_walls", "box_goal", *PHYSICS_VARIANTS, "pairs2",
                "mjx_capsule_mesh", "no_contacts")
