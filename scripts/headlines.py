#!/usr/bin/env python3
"""The headline table: every kept champion's stored held-out report, and whether it still holds.

    python scripts/headlines.py              # the markdown table, from docs/<name>/heldout-5s.json
    python scripts/headlines.py --check      # fly each report's evaluation again: match or not
    python scripts/headlines.py --write      # put the table into README.md and RESULTS.md
    python scripts/headlines.py --check --reports r.json   # any report evaluate.py --json wrote

Each kept champion's report is written once by

    python scripts/evaluate.py --checkpoint docs/<name> --flights 2000 --random-genomes 0 \\
        --json docs/<name>/heldout-5s.json

and records its own settings (flights aimed at, held-out seed, episode length, backend, the
physics flown). --check flies the same evaluation again from those settings and compares every
policy's completed flights, outcome counts and arm contacts with the stored ones: on the cpu
backend they are deterministic, so anything but an exact match says the code or the files have
changed since the report was written. Exit status: 0 when every report matches, 1 otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from shaper.usage import UsageError, script  # noqa: E402

REPORT = "heldout-5s.json"
DOCUMENTS = ("README.md", "RESULTS.md")
BEGIN, END = "<!-- headlines: begin (scripts/headlines.py --write) -->", "<!-- headlines: end -->"
COLUMNS = ("target_wall", "goal_box", "cannon", "safe_wall")

# What makes an evolution strategy's run directory's champion its distribution's mean.
MEAN_CHAMPION = "`python scripts/champion.py --checkpoint RUN --genome mean --out RUN --replace`"

# The kept champions, best first: where each came from. The figures come from their reports.
KEPT = {
    "champion": dict(
        what="goal box: `docs/champion-3substeps`'s genome trained on at 6 substeps (OpenAI-ES, 512 x 8, "
             "learning rate 0.01); the mean at generation 50",
        trained="1,389 s of generations at 3 substeps (240), then 387 s at 6 (50 generations, one H100)",
        command="`python scripts/evolve.py --preset goal_gpu --start-from docs/champion-3substeps "
                "--substeps 6 --learning-rate 0.01 --seed 2 --generations 80 --checkpoint-every 5`, "
                "generation 50's mean (`docs/champion/README.md`)"),
    "champion-3substeps": dict(
        what="goal box: OpenAI-ES, 512 x 8, tanh 32, `sincos_goal`, `goal` table; the mean at generation 240",
        trained="1,389 s of generations to generation 240, one GPU (H200 for 1-93, H100 for 94-240; 3 calls)",
        command="`python scripts/evolve.py --preset goal_gpu`, then " + MEAN_CHAMPION),
    "goal-cpu": dict(
        what="goal box on a CPU: `--preset goal_cpu` (64 x 8, tanh 32, `sincos_goal`, `goal` table); the mean at generation 490",
        trained="1,745 s of generations, this 2-core CPU (400 generations, then resumed to 490)",
        command="`python scripts/evolve.py --preset goal_cpu`, then " + MEAN_CHAMPION),
    "goal-cpu-strict": dict(
        what="goal box on a CPU: `docs/goal-cpu` trained on under the `goal_strict` table (target wall -2,000), "
             "learning rate 0.01; the mean at generation 100",
        trained="1,745 s of generations (`docs/goal-cpu`), then 267 s (100 generations), this 2-core CPU",
        command="`python scripts/evolve.py --preset goal_cpu --start-from docs/goal-cpu --single-table goal_strict "
                "--learning-rate 0.01 --generations 100`"),
    "goal-strict-gpu": dict(
        what="goal box on one GPU in 15 minutes: `--preset goal_strict_gpu` (512 x 8; 150 generations of `goal`, "
             "then 40 of `goal_strict` at learning rate 0.01), seed 2; the mean at generation 190",
        trained="741 s of generations, one H100 (2 calls; 14 min 33 s the two commands)",
        command="`python scripts/evolve.py --preset goal_strict_gpu --seed 2`"),
    "goal-strict-cpu": dict(
        what="goal box on a CPU in 30 minutes: `--preset goal_strict_cpu` (64 x 8; 390 generations of `goal`, "
             "then 100 of `goal_strict` at learning rate 0.01); the mean at generation 490",
        trained="1,670 s of generations, this 2-core CPU (28 min 59 s the command)",
        command="`python scripts/evolve.py --preset goal_strict_cpu`"),
    "defend-seed6": dict(
        what="defend: the bare CPU command at `--seed 6` (`--preset defend`); beats the interceptor on fresh flights",
        trained="150 generations, a device's CPU cores (2 threads; 2 calls)",
        command="`python scripts/evolve.py --seed 6`"),
    "champion-gpu": dict(
        what="defend: the bare GPU run, `--preset gpu` (3-D contact mend)",
        trained="604 s of generations, one H100 (2 calls)",
        command="`python scripts/evolve.py` (on a GPU: `--preset gpu`)"),
    "champion-defend": dict(
        what="defend: milestones 43/43/64, `--preset defend`, seed 1 (former physics)",
        trained="5,245 s of generations for a sweep of 10 runs, this 2-core CPU",
        command="`python scripts/evolve.py --preset defend --generations 100 --schedule 43,43,14 "
                "--seeds 5 --vary curriculum=schedule,single`, resumed with `--generations 150`"),
    "champion-2c": dict(
        what="defend: one table, `--preset defend`, seed 0 (former physics)",
        trained="413 s of generations, this 2-core CPU (7 min 34 s the command)",
        command="`python scripts/evolve.py --preset defend`"),
    "residual-champion": dict(
        what="the interceptor plus an evolved linear correction, GA (old scene's training)",
        trained="754 s for 2 seeds, this 2-core CPU",
        command="`python scripts/evolve.py --preset cpu --single --single-table defend --episodes-per-agent 4 "
                "--generations 100 --seeds 2 --observation intercept --base-policy interceptor --output-scale 1`"),
}


def kept_reports(root: pathlib.Path = ROOT) -> list:
    """The stored report of every kept champion that has one, in KEPT's order."""
    return [root / "docs" / name / REPORT for name in KEPT
            if (root / "docs" / name / REPORT).exists()]


def missing_reports(root: pathlib.Path = ROOT) -> list:
    return [name for name in KEPT if not (root / "docs" / name / REPORT).exists()]


def read_report(path) -> dict:
    path = pathlib.Path(path)
    try:
        report = json.loads(path.read_text())
    except FileNotFoundError:
        raise UsageError(f"{str(path)!r}: no such report") from None
    except json.JSONDecodeError as e:
        raise UsageError(f"{str(path)!r} is damaged: not JSON ({e})") from None
    if "champion" not in report.get("policies", {}):
        raise UsageError(f"{str(path)!r}: not a report of one champion (evaluate.py --checkpoint ... --json)")
    return report


def share(policy: dict, outcome: str) -> str:
    low, high = policy["intervals"][outcome]
    return f"{100 * policy['outcomes'][outcome]:.1f} % [{100 * low:.1f}-{100 * high:.1f}]"


def table(paths) -> str:
    """The markdown headline table of these reports: one row per champion, named by its
    directory (for a kept champion's, KEPT says how it was trained)."""
    head = ["champion", "target wall", "goal box", "cannon", "safe wall", "flights", "what",
            "trained", "command"]
    lines = ["| " + " | ".join(head) + " |",
             "| --- | " + " | ".join(["---:"] * 5) + " | --- | --- | --- |"]
    for path in paths:
        path = pathlib.Path(path)
        report, name = read_report(path), path.parent.name
        champion = report["policies"]["champion"]
        kept_here = path.parent.parent.resolve() == (ROOT / "docs").resolve()
        kept = KEPT.get(name) if kept_here else None
        kept = kept or dict(what="", trained="", command="")
        cells = [f"`docs/{name}`" if kept_here else f"`{path.parent}`",
                 *(share(champion, o) for o in COLUMNS),
                 f"{champion['flights']:,}", kept["what"], kept["trained"], kept["command"]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def counts(report: dict) -> dict:
    """Per policy: completed flights, each outcome's count, and the arm contacts."""
    out = {}
    for name, p in report["policies"].items():
        n = p["flights"]
        out[name] = {"flights": n,
                     **{o: round((s or 0.0) * n) for o, s in p["outcomes"].items()},
                     "arm_contacts": round((p["arm_contacts_per_flight"] or 0.0) * n)}
    return out


def fly_again(report: dict, log=None) -> dict:
    """The report's evaluation flown again from its recorded settings: its checkpoint, flights
    aimed at, seed, episode length, backend and physics (random genomes and the interceptor
    as the report has them)."""
    from shaper import checkpoints, evaluate, report as report_lib, scene
    if report.get("against"):
        raise UsageError("a report of several champions (--against): check it with evaluate.py")
    checkpoint = pathlib.Path(report["checkpoint"])
    if not checkpoint.exists() and (ROOT / checkpoint).exists():
        checkpoint = ROOT / checkpoint
    champion = checkpoints.load_champion(checkpoint)
    physics = dict(report["physics"])
    physics["shapes"] = tuple(physics["shapes"])
    physics = scene.Physics(**physics)
    policies = report["policies"]
    config = evaluate.EvalConfig(
        flights=report["flights_aimed"], seed=report["seed"],
        episode_steps=report["episode_steps"], backend=report["backend"],
        random_genomes=policies["random"]["agents"] if "random" in policies else 0,
        scripted="interceptor" in policies)
    result = evaluate.evaluate(config, champion.genome, physics=physics,
                               rules_config=champion.config.rules,
                               policy_config=champion.config.policy_config(),
                               checkpoint=str(report["checkpoint"]), log=log)
    return report_lib.to_json(result)


def differences(stored: dict, flown: dict) -> list:
    """Every count that differs between two reports, as 'policy outcome: stored -> now'."""
    a, b = counts(stored), counts(flown)
    out = [f"{name}: missing now" for name in a if name not in b]
    out += [f"{name}: not in the stored report" for name in b if name not in a]
    for name in a:
        if name in b:
            out += [f"{name} {k}: {v} stored, {b[name].get(k)} now"
                    for k, v in a[name].items() if b[name].get(k) != v]
    return out


def replace_table(text: str, new: str, where: str) -> str:
    if BEGIN not in text or END not in text:
        raise UsageError(f"{where} has no headline table between {BEGIN!r} and {END!r}")
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    return f"{head}{BEGIN}\n{new}\n{END}{tail}"


def stored_table(text: str) -> str:
    """The table between the markers of a document."""
    return text.split(BEGIN, 1)[1].split(END, 1)[0].strip()


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--reports", nargs="+", metavar="JSON",
                   help="stored reports (default: each kept champion's docs/<name>/heldout-5s.json)")
    p.add_argument("--check", action="store_true",
                   help="fly each report's evaluation again and say whether its counts match")
    p.add_argument("--write", action="store_true",
                   help="write the table into README.md and RESULTS.md between their markers")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p.parse_args(argv)


@script("headlines.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    paths = [pathlib.Path(p) for p in args.reports] if args.reports else kept_reports()
    if not paths:
        raise UsageError("no stored reports: give --reports, or write docs/<name>/heldout-5s.json")
    text = table(paths)
    print(text)
    if not args.reports:
        for name in missing_reports():
            print(f"note: docs/{name} has no {REPORT} yet: its row is left out", file=sys.stderr)
    if args.write:
        for doc in DOCUMENTS:
            path = ROOT / doc
            path.write_text(replace_table(path.read_text(), text, doc))
            print(f"wrote the table into {doc}", file=sys.stderr)
    if not args.check:
        return 0
    log = None if args.quiet else (lambda line: print(line, file=sys.stderr, flush=True))
    bad = 0
    for path in paths:
        stored = read_report(path)
        wrong = differences(stored, fly_again(stored, log))
        bad += bool(wrong)
        print(f"{path}: " + ("match" if not wrong else "MISMATCH: " + "; ".join(wrong)))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
