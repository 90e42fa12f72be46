#!/usr/bin/env python3
"""How many launches drawn from the original program's raw ranges would miss the target wall
in free flight (no arm): the share that hits the ceiling, the floor or the goal box instead.

    python scripts/launch_stats.py [--launches 100000] [--seed 0]
"""

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np

from shaper import rules, scene


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--launches", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    scn = scene.load()
    consts = rules.make_consts(scn)
    raw = rules.RulesConfig(aim_at_target=False, launch_pool=1)
    keys = jax.random.split(jax.random.key(args.seed), args.launches)
    episode, pool, _, _ = jax.vmap(lambda k: rules.reset_episode(raw, consts, k))(keys)
    launch = jax.tree.map(lambda x: x[:, 0], pool)
    radius = consts.shape_radius[launch.shape]
    no_goal = consts.replace(goal_half=jnp.array([-10.0, -10.0]))  # a goal box that is nowhere
    check = lambda c: np.asarray(jax.vmap(lambda fr, gc, s, v, r: rules.free_flight_hits_target(
        c, fr, gc, s, v, r))(episode.fires_right, episode.goal_centre, launch.position,
                             launch.velocity, radius))
    reaches = check(consts)
    walls_only = check(no_goal)
    print(f"{args.launches} raw launches (original ranges, both sides, all shapes):")
    print(f"  reach the target wall in free flight: {reaches.mean():.1%}")
    print(f"  hit the ceiling or floor first:       {1 - walls_only.mean():.1%}")
    print(f"  hit the goal box first:               {walls_only.mean() - reaches.mean():.1%}")
    for side, name in ((True, "cannon left, firing right"), (False, "cannon right, firing left")):
        m = np.asarray(episode.fires_right) == side
        print(f"  {name}: reach {reaches[m].mean():.1%}, ceiling/floor {1 - walls_only[m].mean():.1%}")


if __name__ == "__main__":
    main()
