#!/usr/bin/env python3
"""Check the physics on many random-network flights: escapes from the arena and energy of arm
contacts (shaper/checks.py), on either backend.

    python scripts/physics_check.py                            # cpu, 32 agents x 2 episodes x 1,200 steps
    python scripts/physics_check.py --backend mjx --agents 2048 --substeps 8

Prints the arm contacts checked, the largest ratio of outgoing speed to (incoming + 2 x link
speed), how many exceed 1 and 1 + 1 m/s of slack, the same for contacts with one link within
the polygon's reach and with two or more (where it may be pinched between them), and the
states past a wall's outer face.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))


PHYSICS_FLAGS = ("substeps", "solver_iterations", "ls_iterations", "joint_gain")


def main(argv=None) -> int:
    from shaper import scene
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--backend", choices=("cpu", "mjx"), default="cpu")
    p.add_argument("--agents", type=int, default=32, help="random networks")
    p.add_argument("--episodes", type=int, default=2, help="episodes per agent")
    p.add_argument("--steps", type=int, default=1200, help="control steps per episode")
    # The physics settings the energy of arm contacts depends on (docs/scene.md, "Physics you can
    # trust"); each defaults to the model's (shaper.scene.Physics).
    defaults = scene.Physics()
    for name, what in zip(PHYSICS_FLAGS, ("physics steps per control step", "Newton iterations",
                                          "Newton line-search iterations",
                                          "the velocity servos' kv as a share of their full gains")):
        default = getattr(defaults, name)
        p.add_argument("--" + name.replace("_", "-"), type=type(default), default=default, help=what)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args(argv)
    for name in ("agents", "episodes", "steps"):
        if getattr(args, name) < 1:
            p.error(f"--{name}={getattr(args, name)}: must be >= 1")
    import jax
    import numpy as np
    from shaper import checks, evaluate, rules
    from shaper import policy as policy_lib
    try:
        physics = scene.Physics(**{name: getattr(args, name) for name in PHYSICS_FLAGS})
    except ValueError as e:
        p.error(str(e))
    config = policy_lib.PolicyConfig(inputs=len(rules.observation_names(rules.RulesConfig())))
    backend = evaluate.cached_backend(args.backend, physics, rules.RulesConfig())
    genomes = jax.numpy.asarray(evaluate.random_genomes(config, args.seed, args.agents))
    keys = evaluate.held_out_keys(args.seed, args.episodes)
    _, trace = backend.run(policy_lib.make_policy(config), genomes, keys, args.steps, record=True)
    speeds = checks.contact_speeds(backend.scene, trace["qpos"], trace["events"], trace["shape"])
    ratio, slack = speeds.ratio(), speeds.ratio(slack=1.0)
    by_links = {}
    for name, rows in (("one_link", speeds.links <= 1), ("two_or_more_links", speeds.links >= 2)):
        by_links[name] = {"contacts": int(rows.sum()),
                          "over_1_with_1ms_slack": int((slack[rows] > 1).sum()),
                          "largest_ratio_with_1ms_slack": float(slack[rows].max(initial=0.0))}
    worst = int(np.argmax(ratio)) if ratio.size else None
    report = {"backend": args.backend, **{name: getattr(physics, name) for name in PHYSICS_FLAGS},
              "agents": args.agents,
              "episodes": args.episodes, "steps": args.steps, "contacts": int(ratio.size),
              "largest_ratio": float(ratio.max(initial=0.0)),
              "over_1": int((ratio > 1).sum()), "over_1_with_1ms_slack": int((slack > 1).sum()),
              "largest_ratio_with_1ms_slack": float(slack.max(initial=0.0)), **by_links,
              "largest_outgoing_speed": float(speeds.outgoing.max(initial=0.0)),
              "worst": None if worst is None else {
                  "incoming": float(speeds.incoming[worst]), "outgoing": float(speeds.outgoing[worst]),
                  "link": float(speeds.link[worst]), "links": int(speeds.links[worst])},
              "escapes": checks.escapes(backend.scene, trace["qpos"])}
    print(json.dumps(report, indent=1))
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
