#!/usr/bin/env python3
"""How many launches drawn from the original program's raw ranges would miss the target wall
in free flight (no arm): the share that hits the ceiling, the floor or the goal box instead.
And what the arm has to work with: when and how high the aimed launches (the ones training
and evaluation fly) cross the vertical line through the arm's base.

    python scripts/launch_stats.py [--launches 100000] [--seed 0]
"""

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

import jax
import jax.numpy as jnp
import numpy as np

from shaper import launch as launch_lib, observation, rules, scene


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--launches", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    scn = scene.load()
    consts = rules.make_consts(scn)
    raw = rules.RulesConfig(aim_at_target=False, launch_pool=1)
    keys = jax.random.split(jax.random.key(args.seed), args.launches)
    episode, pool, _, _ = jax.vmap(lambda k: launch_lib.reset_episode(raw, consts, k))(keys)
    launch = jax.tree.map(lambda x: x[:, 0], pool)
    radius = consts.shape_radius[launch.shape]
    no_goal = consts.replace(goal_half=jnp.array([-10.0, -10.0]))  # a goal box that is nowhere
    check = lambda c: np.asarray(jax.vmap(lambda fr, gc, s, v, r: launch_lib.free_flight_hits_target(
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

    aimed = rules.RulesConfig(launch_pool=1)
    _, pool, _, _ = jax.vmap(lambda k: launch_lib.reset_episode(aimed, consts, k))(keys)
    launch = jax.tree.map(lambda x: x[:, 0], pool)
    still = jnp.zeros(len(scene.OBJECTS), bool)
    cross = jax.vmap(lambda p, v: observation.crossing(consts, rules.View(
        polygon_pos=p, polygon_angle=0.0, polygon_vel=v, polygon_angvel=0.0, joint_angle=jnp.zeros(3),
        joint_vel=jnp.zeros(3), touching=still, finite=True), jnp.zeros(2)))
    approaching, t, z = (np.asarray(x) for x in cross(launch.position, launch.velocity))
    q = (5, 25, 50, 75, 95)
    fmt = lambda x: " ".join(f"{v:.2f}" for v in np.percentile(x[approaching], q))
    print(f"{args.launches} aimed launches, crossing the arm's vertical (x of the base), "
          f"percentiles {q}:")
    print(f"  seconds after the launch: {fmt(t)}")
    print(f"  height above the base, m: {fmt(z)}; above it: {(z[approaching] > 0).mean():.1%}")
    reach = float(consts.link_lengths.sum())
    print(f"  a half turn of the straight arm at {scene.Physics().max_joint_rate:g} rad/s takes "
          f"{np.pi / scene.Physics().max_joint_rate:.2f} s; its reach is {reach:.2f} m")


if __name__ == "__main__":
    main()
