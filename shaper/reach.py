"""What the arm can reach at all: which ends of a flight some scripted motion of the arm gets.

A measured limit for learning. Many open-loop arm motions (`policy.Program`: joint rates
timed from the launch) fly the same held-out first flights, each from the arm's rest pose,
hanging down, as every episode starts. A flight's end is *reachable* when at least one motion
gets it. The share of flights where the goal box or the cannon is reachable bounds from
below what a policy that meets each flight with the right motion could get on first flights;
the best single motion is what one fixed motion gets on all of them. The reachable share
grows with the number of motions tried: `union_curve` shows whether it has levelled off.

Between the two, `selector_shares` measures a scripted policy that a network could in
principle be: it reads the launch (cannon height, aim, speed, shape: what the rules draw) and
flies the motion that scored best on the k most similar launches of other flights (k-nearest
neighbours, cross-validated: a flight's own outcome never picks its motion), scoring the goal
box or the cannon 1 and, in its second form, the target wall -1.

Only the first flight of an episode is measured: later flights find the arm wherever the last
one left it, so they differ between motions.
"""

from __future__ import annotations

import dataclasses

import jax
import numpy as np

from shaper import evaluate, policy as policy_lib, rules, scene as scene_lib, stats

# The ends whose reach is measured: the goal box and the cannon, each and together.
WANTED = ("goal_box", "cannon")


@dataclasses.dataclass(frozen=True)
class ReachConfig:
    """Settings of a reach measurement."""

    flights: int = 1000              # held-out first flights (episodes), half per cannon side
    programs: int = 256              # open-loop motions tried on every flight, the still arm first
    segments: int = 4                # joint-rate segments of a motion
    segment_seconds: float = 0.25    # each segment's length: 4 x 0.25 s covers the crossings
    seconds: float = 3.0             # flown per flight; a flight not ended by then counts as none
    seed: int = 0                    # held-out episodes (evaluate.held_out_keys) and the motions
    episodes_per_run: int = 10       # episodes per backend call (its trace: programs x episodes x steps)
    threads: int | None = None

    def __post_init__(self):
        for name in ("flights", "programs", "segments", "episodes_per_run"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name}={value!r}: must be an integer >= 1")
        if self.flights % 2:
            raise ValueError(f"flights={self.flights}: must be even (half per cannon side)")
        for name in ("segment_seconds", "seconds"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}={getattr(self, name)!r}: must be > 0 s")

    @property
    def steps(self) -> int:
        return int(round(self.seconds * scene_lib.CONTROL_HZ))


def programs(config: ReachConfig) -> np.ndarray:
    """(programs, segments, 3) motions in [-1, 1] (rates over the joint limit): the still arm,
    then half drawn uniformly, half bang-bang (each rate -1, 0 or +1), interleaved."""
    key_u, key_b = jax.random.split(jax.random.fold_in(jax.random.key(config.seed), 0x524541))
    shape = (config.programs, config.segments, 3)
    uniform = np.asarray(jax.random.uniform(key_u, shape, minval=-1.0, maxval=1.0))
    bang = np.asarray(jax.random.randint(key_b, shape, -1, 2)).astype(np.float32)
    out = np.where((np.arange(config.programs) % 2 == 0)[:, None, None], uniform, bang)
    out[0] = 0.0
    return out.astype(np.float32)


def first_flight_ends(config: ReachConfig, physics: scene_lib.Physics,
                      rules_config: rules.RulesConfig, motions, log=None) -> dict:
    """Fly every motion (K, S, 3) on the held-out first flights: {"end": (K, E) indices into
    evaluate.ENDS (-1: not ended within config.seconds), "fires_right": (E,) bool, "features":
    (E, len(FEATURES)) of each flight's launch}."""
    policy = policy_lib.Program(rules_config, segment_seconds=config.segment_seconds,
                                max_rate=physics.max_joint_rate)
    params = {"rates": jax.numpy.asarray(motions)}
    keys = evaluate.held_out_keys(config.seed, config.flights)
    ends = np.full((len(motions), config.flights), -1)
    fires_right = np.zeros(config.flights, bool)
    features = np.zeros((config.flights, len(FEATURES)))
    sides = evaluate.cannon_sides(rules_config)
    for side, episodes in zip(sides, np.array_split(np.arange(config.flights), len(sides))):
        side_rules = dataclasses.replace(rules_config, cannon_side=side)
        backend = evaluate.cached_backend("cpu", physics, side_rules, config.threads)
        fires_right[episodes], features[episodes] = launch_features(side_rules, backend.scene,
                                                                    keys[episodes])
        for at in range(0, len(episodes), config.episodes_per_run):
            these = episodes[at: at + config.episodes_per_run]
            chunk = np.resize(these, config.episodes_per_run)   # one batch shape, one compile
            _, trace = backend.run(policy, params, keys[chunk], config.steps, record=True)
            flights = evaluate.split_flights(trace["events"][:, :len(these)], flights=1,
                                             ending=evaluate.flight_ends(side_rules))
            ends[:, these] = flights["end"][..., 0]
            if log:
                log(f"  episodes {these[0]}..{these[-1]} of {config.flights} (cannon {side})")
    return {"end": ends, "fires_right": fires_right, "features": features}


# What the rules draw for a first flight, as the selector reads it (the cannon's frame: the aim
# mirrored for a cannon on the right).
FEATURES = ("cannon_height", "aim", "speed", "shape")


def launch_features(rules_config: rules.RulesConfig, scene: scene_lib.Scene, keys):
    """(fires_right (n,), features (n, len(FEATURES))) of the first flights of the episodes
    `keys` (n,), as the backends draw them (evaluate.flight_launches)."""
    fires_right, height, launch = evaluate.flight_launches(
        rules_config, rules.make_consts(scene), keys, 1)
    aim = np.where(fires_right, launch.angle[:, 0], np.pi - launch.angle[:, 0])
    aim = np.angle(np.exp(1j * aim))
    features = np.stack([height, aim, launch.speed[:, 0], launch.shape[:, 0]], -1)
    return np.asarray(fires_right, bool), features.astype(np.float64)


def selector_choices(score, features, k: int = 7, folds: int = 2, seed: int = 0) -> np.ndarray:
    """(E,) the motion a k-nearest-neighbour selector flies on each flight: among the flights
    of the other folds, the k nearest in (cannon height, aim, speed), each scaled by its
    spread, those of the same shape first, the motion of the highest summed score on them
    (ties: the lower index). score (K, E): each motion's score on each flight (1 where it
    succeeds)."""
    score = np.asarray(score, np.float64)
    E = score.shape[1]
    x = features[:, :3] / np.maximum(features[:, :3].std(axis=0), 1e-9)
    shape = features[:, 3].astype(int)
    fold = np.random.default_rng(seed).permutation(E) % folds
    choice = np.zeros(E, np.int64)
    for f in range(folds):
        test, train = np.flatnonzero(fold == f), np.flatnonzero(fold != f)
        distance = np.linalg.norm(x[test, None] - x[None, train], axis=-1)   # (test, train)
        # Another shape counts as farther than any launch of the same shape.
        distance += np.where(shape[test, None] != shape[None, train], 1e6, 0.0)
        near = train[np.argsort(distance, axis=1, kind="stable")[:, :k]]       # (test, k)
        choice[test] = np.argmax(score[:, near].sum(axis=-1), axis=0)
    return choice


# The selectors reported: each scores a motion 1 for a flight to the goal box or the cannon,
# minus this for a flight to the target wall.
TARGET_WALL_PENALTIES = (0.0, 1.0)


def selector_shares(ends, features, penalty: float, k: int = 7, folds: int = 2,
                    seed: int = 0) -> dict:
    """What the cross-validated selector that scores goal-or-cannon 1 and the target wall
    -penalty gets: each outcome's share of the flights, with its interval."""
    masks = outcome_masks(ends)
    choice = selector_choices(masks["goal_or_cannon"] - penalty * masks["target_wall"],
                              features, k, folds, seed)
    flights = np.arange(len(choice))
    return {"target_wall_penalty": penalty, "k": k, "folds": folds,
            **{name: _share(hit[choice, flights]) for name, hit in masks.items()}}


def _share(hit) -> dict:
    hit = np.asarray(hit, bool)
    low, high = stats.wilson_interval(int(hit.sum()), hit.size)
    return {"share": float(hit.mean()), "interval": [low, high], "flights": int(hit.size)}


def outcome_masks(ends) -> dict:
    """{name: bool array like ends}: each of WANTED, "goal_or_cannon", "target_wall" and
    "off_target_wall" (ended elsewhere)."""
    index = {name: evaluate.ENDS.index(name) for name in WANTED + ("target_wall",)}
    masks = {name: ends == index[name] for name in WANTED + ("target_wall",)}
    masks["goal_or_cannon"] = masks["goal_box"] | masks["cannon"]
    masks["off_target_wall"] = (ends >= 0) & ~masks["target_wall"]
    return masks


def union_curve(hit, counts) -> list:
    """The reachable share with the first k motions, for k in counts: hit (K, E) bool."""
    hit = np.asarray(hit, bool)
    return [{"programs": int(k), **_share(hit[:k].any(axis=0))} for k in counts
            if k <= hit.shape[0]]


def summary(ends, fires_right, features=None) -> dict:
    """What the motions reach on the flights: per outcome, the reachable share (some motion),
    the best single motion's share, the still arm's (motion 0) and the union curve; given the
    launches' features, the selectors' shares; the share no motion ends within the time flown;
    and each cannon side's reachable goal-or-cannon share."""
    K = ends.shape[0]
    counts = sorted({min(K, 2 ** i) for i in range(K.bit_length() + 1)})
    out = {"programs": int(K), "flights": int(ends.shape[1]), "outcomes": {}}
    masks = outcome_masks(ends)
    for name, hit in masks.items():
        best = int(hit.mean(axis=1).argmax())
        out["outcomes"][name] = {
            "reachable": _share(hit.any(axis=0)), "best_program": {"index": best, **_share(hit[best])},
            "still": _share(hit[0]), "curve": union_curve(hit, counts)}
    gc = masks["goal_or_cannon"].any(axis=0)
    out["goal_or_cannon_by_side"] = {
        side: _share(gc[fires_right == (side == "left")]) for side in evaluate.SIDES
        if (fires_right == (side == "left")).any()}
    out["unended"] = _share((ends < 0).all(axis=0))
    if features is not None:
        out["selectors"] = [selector_shares(ends, features, p) for p in TARGET_WALL_PENALTIES]
    return out


def format_summary(report: dict) -> str:
    pct = lambda s: f"{s['share']:.1%} [{s['interval'][0]:.1%}-{s['interval'][1]:.1%}]"
    lines = [f"{report['flights']} first flights, {report['programs']} motions each "
             "(motion 0: the still arm)",
             "| outcome | reachable (some motion) | best single motion | still arm |",
             "| --- | ---: | ---: | ---: |"]
    for name, o in report["outcomes"].items():
        lines.append(f"| {name} | {pct(o['reachable'])} | {pct(o['best_program'])} | {pct(o['still'])} |")
    curve = report["outcomes"]["goal_or_cannon"]["curve"]
    lines.append("goal_or_cannon reachable with the first k motions: " + ", ".join(
        f"{c['programs']}: {c['share']:.1%}" for c in curve))
    for sel in report.get("selectors", ()):
        lines.append(f"a selector that picks a motion from the launch ({sel['k']} nearest launches, "
                     f"{sel['folds']}-fold cross-validated; target wall scored "
                     f"-{sel['target_wall_penalty']:g}): goal_or_cannon {pct(sel['goal_or_cannon'])}, "
                     f"target_wall {pct(sel['target_wall'])}")
    lines.append(f"no motion ends the flight within the time flown: {pct(report['unended'])}")
    lines.append("goal_or_cannon reachable by cannon side: " + ", ".join(
        f"{side} {pct(s)}" for side, s in report["goal_or_cannon_by_side"].items()))
    return "\n".join(lines)
