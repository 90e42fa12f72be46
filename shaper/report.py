"""The report of a held-out evaluation (shaper.evaluate.Evaluation): what its flights say, and
how it prints.

Every share comes with its 95 % Wilson interval, over all flights and per slice (cannon side,
cannon height and launch speed in thirds of their ranges, shape, flight index in the episode);
two policies are compared by McNemar's mid-p test on the flights both completed, with Holm's
adjustment over the report's pairs. `to_json` makes the report, a JSON-able dict; the
`format_*` functions and `markdown` print it, from the dict alone (a report read back from a
file prints the same).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np

from shaper import rules, scoring, stats
from shaper.evaluate import ENDS, SIDES, Evaluation, cannon_sides, flight_ends

_ARM = rules.EVENTS.index("arm_contact")
# Flight index groups of the episode (1-based, inclusive; None: no upper end). The first flight
# starts with the arm at rest, hanging down; later ones find it where the last one left it.
FLIGHT_INDEX_GROUPS = ((1, 1), (2, 5), (6, 20), (21, None))
SLICE_FAMILIES = ("cannon_side", "cannon_height", "launch_speed", "shape", "flight_index")
# The outcome the paired comparisons test: the one the arm is there to prevent; and the end
# the arm is paid most for, tested too (the cannon and the safe wall are shares of their own).
COMPARED = "target_wall"
GOAL = "goal_box"


def outcome_summary(ends) -> dict:
    """Flights, the share of each of ENDS and its 95 % Wilson interval, of ends (N,) (indices
    into ENDS). No flights: shares None, intervals [0, 1]."""
    ends = np.asarray(ends).reshape(-1)
    n = len(ends)
    counts = {e: int(np.sum(ends == i)) for i, e in enumerate(ENDS)}
    return {"flights": n,
            "outcomes": {e: (k / n if n else None) for e, k in counts.items()},
            "intervals": {e: list(stats.wilson_interval(k, n)) for e, k in counts.items()}}


def _thirds(values, bounds, unit: str):
    """(labels (3,), codes of `values` 0..2): thirds of the range `bounds` (lo, hi)."""
    lo, hi = bounds
    edges = lo + (hi - lo) * np.array([0.0, 1 / 3, 2 / 3, 1.0])
    labels = tuple(f"{a:.2f}..{b:.2f} {unit}" for a, b in zip(edges[:-1], edges[1:]))
    # A degenerate range (lo == hi) puts everything in the first third.
    codes = np.clip(np.searchsorted(edges[1:-1], values, side="right"), 0, 2) if hi > lo else \
        np.zeros(np.shape(values), int)
    return labels, codes


def flight_index_labels() -> tuple:
    return tuple(f"{a}" if a == b else (f"{a}+" if b is None else f"{a}-{b}")
                 for a, b in FLIGHT_INDEX_GROUPS)


# ------------------------------------------------------------------------------ statistics

def slice_codes(evaluation: Evaluation) -> dict:
    """{family: (labels, codes (E, F) int index into labels)} for SLICE_FAMILIES."""
    E, F = evaluation.shape.shape
    per_episode = lambda x: np.broadcast_to(np.asarray(x)[:, None], (E, F))
    rc = evaluation.rules_config
    index = np.arange(1, F + 1)
    group = np.zeros(F, int)
    for g, (lo, _) in enumerate(FLIGHT_INDEX_GROUPS):
        group[index >= lo] = g
    return {
        "cannon_side": (SIDES, per_episode(np.where(evaluation.fires_right, 0, 1))),
        "cannon_height": _thirds(per_episode(evaluation.cannon_height), rc.cannon_height, "m"),
        "launch_speed": _thirds(evaluation.speed, rc.speed, "m/s"),
        "shape": (tuple(evaluation.shapes), evaluation.shape),
        "flight_index": (flight_index_labels(), np.broadcast_to(group, (E, F))),
    }

def policy_stats(evaluation: Evaluation, name: str) -> dict:
    """Over the completed flights of every agent of `name` (pooled): flights, outcome
    shares with 95 % intervals, arm contacts and mean score per flight under each table,
    and the same shares per slice of the flights."""
    rows = evaluation.rows(name)
    end, done = evaluation.end[rows], evaluation.completed[rows]            # (agents, E, F)
    summary = outcome_summary(end[done])
    flights = summary["flights"]
    counts = np.zeros(len(rules.EVENTS))
    for i, e in enumerate(ENDS):
        counts[rules.EVENTS.index(e)] = np.sum(end[done] == i)
    counts[_ARM] = evaluation.contacts[rows][done].sum()
    per_flight = lambda x: float(x / flights) if flights else None
    hits = {}
    for e in evaluation.rules_config.continuing:
        flight_hits = (np.zeros(end.shape, np.int64) if evaluation.hits is None
                       else evaluation.hits[rows][..., ENDS.index(e)])[done]
        counts[rules.EVENTS.index(e)] += flight_hits.sum()
        with_hit = int(np.sum(flight_hits > 0))
        hits[e] = {"per_flight": per_flight(flight_hits.sum()),
                   "flights_with": with_hit / flights if flights else None,
                   "interval": list(stats.wilson_interval(with_hit, flights))}
    slices = {family: [dict(slice=label, **outcome_summary(end[done & (codes == i)]))
                       for i, label in enumerate(labels)]
              for family, (labels, codes) in slice_codes(evaluation).items()}
    per_episode = None
    if evaluation.episode_counts is not None:
        c = evaluation.episode_counts[rows].reshape(-1, len(rules.EVENTS)).astype(float)
        c[:, rules.EVENTS.index("launches")] += 1      # the trace holds the relaunches
        score = lambda t: scoring.points(c, scoring.table_weights(t))
        mean_ci = lambda x: [float(x.mean()), float(1.96 * x.std(ddof=1) / np.sqrt(len(x)))
                             if len(x) > 1 else None]
        per_episode = {"episodes": len(c),
                       "events": {e: float(c[:, i].mean()) for i, e in enumerate(rules.EVENTS)},
                       # mean and the half width of its 95 % (normal) interval
                       "score": {t: mean_ci(score(t)) for t in scoring.TABLES}}
    return {"agents": len(rows), **summary,
            "arm_contacts_per_flight": per_flight(counts[_ARM]),
            "hits": hits, "per_episode": per_episode,
            "mean_score": {t: per_flight(scoring.points(counts, scoring.table_weights(t)))
                           for t in scoring.TABLES},
            "slices": slices}

def compare(evaluation: Evaluation, a: str, b: str, outcome: str = COMPARED) -> dict:
    """McNemar's mid-p test of policies `a` and `b` on `outcome` (one of ENDS, or several
    joined by '+': "goal_box+cannon"), on the flights both completed. A policy of several
    agents (the random genomes) is tested agent against agent and the weakest result
    (largest p) is kept: the claim must hold against each. `significant` and `fewer` are
    for this comparison alone (see `comparisons`)."""
    k = [ENDS.index(name) for name in outcome.split("+")]
    tests = []
    for i, j in itertools.product(evaluation.rows(a), evaluation.rows(b)):
        both = evaluation.completed[i] & evaluation.completed[j]
        tests.append(stats.paired_test(np.isin(evaluation.end[i][both], k),
                                       np.isin(evaluation.end[j][both], k)))
    worst = max(tests, key=lambda t: t["p_value"])
    fewer = None
    if worst["significant"]:
        fewer = a if worst["share_a"] < worst["share_b"] else b
    return {"a": a, "b": b, "outcome": outcome, "tests": len(tests), **worst,
            "fewer": fewer}

def comparisons(evaluation: Evaluation, outcome: str = COMPARED) -> list:
    """`compare` of every pair of policies, in the report's order, each with Holm's
    adjustment over all of them (stats.holm): `p_holm`, `significant_holm` (at ALPHA for
    the family of comparisons) and `fewer_holm` (the policy with fewer, where so)."""
    names = list(dict.fromkeys(evaluation.agents))
    tests = [compare(evaluation, a, b, outcome) for a, b in itertools.combinations(names, 2)]
    for t, p in zip(tests, stats.holm([t["p_value"] for t in tests])):
        t.update(p_holm=p, significant_holm=p < stats.ALPHA,
                 fewer_holm=t["fewer"] if p < stats.ALPHA else None)
    return tests

def launches(evaluation: Evaluation) -> dict:
    """What the flights completed by any agent were: sides, shapes, angle, speed and
    height ranges."""
    flown = evaluation.completed.any(axis=0)                          # (E, F)
    E, F = flown.shape
    right = np.broadcast_to(evaluation.fires_right[:, None], (E, F))[flown]
    aim = np.rad2deg(evaluation.aim[flown])
    # Elevation above horizontal, whichever way the cannon fires.
    elevation = (np.where(right, aim, 180.0 - aim) + 180.0) % 360.0 - 180.0
    shape, speed = evaluation.shape[flown], evaluation.speed[flown]
    span = lambda x: [float(x.min()), float(x.max())] if x.size else None
    return {"flights": int(flown.sum()), "fires_right": float(right.mean()) if right.size else 0.0,
            "shapes": {s: int(np.sum(shape == i)) for i, s in enumerate(evaluation.shapes)},
            "elevation_deg": span(elevation), "speed": span(speed),
            "cannon_height": span(evaluation.cannon_height)}

def to_json(evaluation: Evaluation) -> dict:
    """The report of `evaluation`, a JSON-able dict: what it flew, and per policy its shares,
    intervals, slices and scores; the paired tests on the target wall and on the goal box."""
    names = list(dict.fromkeys(evaluation.agents))   # champions first, then the baselines
    c = evaluation.config
    return {"flights_aimed": c.flights, "seed": c.seed, "episodes": int(evaluation.end.shape[1]),
            "episode_steps": c.episode_steps, "checkpoint": evaluation.checkpoint,
            "backend": c.backend, "physics": dataclasses.asdict(evaluation.physics),
            "cannon_sides": list(cannon_sides(evaluation.rules_config)),
            "flight_ends": list(flight_ends(evaluation.rules_config)),
            "launches": launches(evaluation),
            "slices": {f: list(labels) for f, (labels, _) in slice_codes(evaluation).items()},
            "policies": {p: policy_stats(evaluation, p) for p in names},
            "comparisons": comparisons(evaluation),
            "goal_box_comparisons": comparisons(evaluation, GOAL)}


# ------------------------------------------------------------------------------ printing

def _number(value, spec: str) -> str:
    """A per-flight figure, or '-' where no flight ended (None)."""
    return "-" if value is None else format(value, spec)


def format_table(report: dict) -> str:
    """The JSON report as a terminal table: outcome shares, the target wall's 95 % interval,
    contacts and scores per flight."""
    policies = report["policies"]
    tables = list(scoring.TABLES)
    head = (["policy", "flights"] + [e.replace("_wall", "").replace("_box", "") for e in ENDS]
            + ["target 95% CI", "contacts"] + [f"score:{t}" for t in tables])
    rows = []
    for name, p in policies.items():
        label = name if p["agents"] == 1 else f"{name} (x{p['agents']})"
        rows.append([label, str(p["flights"])] + [_percent(p["outcomes"][e]) for e in ENDS]
                    + [_interval(p["intervals"][COMPARED])]
                    + [_number(p["arm_contacts_per_flight"], ".2f")]
                    + [_number(p["mean_score"][t], ".1f") for t in tables])
    l = report["launches"]
    shapes = ", ".join(f"{k} {v}" for k, v in l["shapes"].items())
    ph = report["physics"]
    notes = [f"held-out episodes: {report['episodes']} of {report['episode_steps']} steps "
             f"(half per cannon side), aimed at {report['flights_aimed']} completed flights per "
             f"agent; seed {report['seed']}, {ph['substeps']} substeps, backend {report['backend']}",
             f"launches: {100 * l['fires_right']:.0f}% firing right; {shapes}; elevation "
             f"{_span(l['elevation_deg'], '.0f')} deg; speed {_span(l['speed'], '.1f')} m/s; "
             f"cannon height {_span(l['cannon_height'], '.2f')} m",
             "outcome shares of completed flights (a random baseline pools its agents); "
             "contacts: arm contacts per flight; score: mean points per flight under each table"]
    for name, p in policies.items():
        e = p.get("per_episode")
        if e:
            notes.append(f"{name}: per whole episode {e['events']['launches']:.1f} launches, "
                         f"{e['events']['arm_contact']:.1f} arm contacts, score 'all' "
                         f"{e['score']['all'][0]:.0f} +- {e['score']['all'][1] or 0:.0f}")
        for e, h in p.get("hits", {}).items():
            notes.append(f"{name}: {e} hits during flights (they do not end one): "
                         f"{h['per_flight']:.2f} a flight, on {_percent(h['flights_with'])} "
                         f"[{_interval(h['interval'])}] of flights")
    return "\n".join(notes + [""] + _columns(head, rows))


def format_slices(report: dict, outcome: str = COMPARED) -> str:
    """Per slice family, a table of `outcome`'s share [95 % interval] (flights) per policy."""
    names = list(report["policies"])
    lines = []
    for family, labels in report["slices"].items():
        head = [f"{outcome} by {family}"] + names
        rows = [[label] + [_cell(report["policies"][p]["slices"][family][i], outcome) for p in names]
                for i, label in enumerate(labels)]
        lines += _columns(head, rows) + [""]
    return "\n".join(lines)


# The report's paired tests: the target wall's, the goal box's (reports written before
# 2026-12-24 tested the goal box and the cannon together).
COMPARISON_KEYS = ("comparisons", "goal_box_comparisons", "goal_or_cannon_comparisons")


def format_comparisons(report: dict, key: str = "comparisons") -> str:
    """One line per pair of policies: their shares of the compared outcome and McNemar's p
    (key "goal_box_comparisons": of the goal box)."""
    comparisons = report.get(key, [])
    outcome = comparisons[0]["outcome"] if comparisons else COMPARED
    lines = [f"paired tests (McNemar mid-p, the flights both completed) on the {outcome} share; "
             f"significant: Holm-adjusted p < {stats.ALPHA} over the {len(comparisons)} "
             "comparisons of this report"]
    for c in comparisons:
        holm_p = c.get("p_holm", c["p_value"])     # reports from before Holm: unadjusted
        fewer = c.get("fewer_holm", c["fewer"])
        verdict = f"{fewer} fewer" if fewer else "no significant difference"
        if fewer is None and c["significant"]:
            verdict += f" (p < {stats.ALPHA} alone)"
        lines.append(f"  {c['a']} {_percent(c['share_a'])} vs {c['b']} {_percent(c['share_b'])} "
                     f"on {c['flights']} flights: p = {c['p_value']:.2g}, Holm {holm_p:.2g}, {verdict}"
                     + (f" (weakest of {c['tests']} agent pairs)" if c["tests"] > 1 else ""))
    return "\n".join(lines)


def markdown(report: dict) -> str:
    """The report as markdown: every policy's outcome shares with 95 % intervals, a table per
    slice family, and the paired comparisons."""
    names = list(report["policies"])
    ends = [e for e in ENDS if e != "nan" or any(report["policies"][p]["outcomes"]["nan"]
                                                 for p in names)]
    md_row = lambda cells: "| " + " | ".join(cells) + " |"
    head = lambda first: [md_row(first + ["flights"] + ends),
                          md_row(["---"] * len(first) + ["---:"] * (1 + len(ends)))]
    share = lambda s, e: (f"{_percent(s['outcomes'][e])} ({_interval(s['intervals'][e])})"
                          if s["flights"] else "-")
    lines = [f"Held-out flights: {report['episodes']} episodes of {report['episode_steps']} "
             f"control steps, {report['physics']['substeps']} substeps, seed {report['seed']}; "
             "each share with its 95 % Wilson interval.", ""] + head(["policy"])
    for p in names:
        s = report["policies"][p]
        lines.append(md_row([p, str(s["flights"])] + [share(s, e) for e in ends]))
    for family, labels in report["slices"].items():
        lines += ["", f"By {family.replace('_', ' ')}:", ""] + head([family, "policy"])
        for i, label in enumerate(labels):
            for p in names:
                s = report["policies"][p]["slices"][family][i]
                lines.append(md_row([label, p, str(s["flights"])] + [share(s, e) for e in ends]))
    for key in COMPARISON_KEYS:
        comparisons = report.get(key, [])
        if not comparisons:
            continue
        lines += ["", f"Paired tests on the {comparisons[0]['outcome']} share (McNemar mid-p on "
                  f"the flights both completed; significant: Holm-adjusted p < {stats.ALPHA} "
                  f"over the {len(comparisons)} comparisons):", "",
                  md_row(["a", "b", "flights", "a", "b", "p", "p (Holm)", "fewer"]),
                  md_row(["---", "---"] + ["---:"] * 5 + ["---"])]
        for c in comparisons:
            fewer = c.get("fewer_holm", c["fewer"])
            lines.append(md_row([c["a"], c["b"], str(c["flights"]), _percent(c["share_a"]),
                                 _percent(c["share_b"]), f"{c['p_value']:.2g}",
                                 f"{c.get('p_holm', c['p_value']):.2g}", fewer or "not significant"]))
    return "\n".join(lines)


def missing_coverage(report: dict) -> list:
    """What the held-out flights lack (a side, a shape), and the policies that completed
    fewer flights than aimed at: empty for a sizeable evaluation."""
    l = report["launches"]
    # A cannon on the left fires right. Reports from before "cannon_sides" flew both.
    flown = report.get("cannon_sides", SIDES)
    gaps = [f"no flights from the {side} cannon" for side, share in
            (("right", 1 - l["fires_right"]), ("left", l["fires_right"]))
            if share == 0 and side in flown]
    gaps += [f"no {s} flights" for s, n in l["shapes"].items() if n == 0]
    gaps += [f"{name} completed {p['flights']} flights per agent, fewer than the "
             f"{report['flights_aimed']} aimed at" for name, p in report["policies"].items()
             if p["flights"] < report["flights_aimed"] * p["agents"]]
    return gaps


def _percent(x) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def _interval(bounds) -> str:
    return f"{100 * bounds[0]:.1f}-{100 * bounds[1]:.1f}%"


def _span(bounds, fmt: str) -> str:
    return "-" if bounds is None else f"{bounds[0]:{fmt}}..{bounds[1]:{fmt}}"


def _cell(summary: dict, outcome: str) -> str:
    if not summary["flights"]:
        return "- (0)"
    return (f"{_percent(summary['outcomes'][outcome])} [{_interval(summary['intervals'][outcome])}] "
            f"({summary['flights']})")


def _columns(head, rows) -> list:
    widths = [max(len(r[i]) for r in [head] + rows) for i in range(len(head))]
    line = lambda r: "  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                               for i, (c, w) in enumerate(zip(r, widths)))
    return [line(head)] + [line(r) for r in rows]
