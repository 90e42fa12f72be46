"""A bench's report: the summary of the cpu studies, the printed table and the JSON file.

The JSON: {"machine": common.machine_info(), "settings": the flags, "results": [record, ...],
"summary": summary(results), "complete": whether the bench ended}."""

from __future__ import annotations

import json
import pathlib

from shaper import scene as scene_lib
from shaper.bench.common import log
from shaper.bench.choices import STUDY_SHAPES


def summary(results) -> dict:
    """Relative costs of the cpu studies: shapes and substeps, at the same population."""
    out = {}
    cpu = [r for r in results if r["backend"] == "cpu"]
    by = {(r["population"], tuple(r["shapes"]), r["substeps"], r["threads"], r["loop"]): r
          for r in cpu}
    default = scene_lib.Physics().substeps
    for (p, shapes, sub, t, loop), r in by.items():
        full = by.get((p, scene_lib.SHAPES, default, t, loop))
        if full is None or r is full:
            continue
        if shapes == STUDY_SHAPES and sub == default:
            out[f"five_shapes_time_factor_p{p}_t{t}_{loop}"] = (
                r["steps_per_second"] / full["steps_per_second"])
        if shapes == scene_lib.SHAPES and sub != default:
            out[f"substeps_{sub}_over_{default}_steps_per_second_p{p}_t{t}_{loop}"] = (
                r["steps_per_second"] / full["steps_per_second"])
    return out


def print_table(results):
    """One line per record: rates, the ceiling and its ratio, compile time, bytes a simulation."""
    head = (f"{'backend':<7} {'kind':<7} {'sims':>6} {'thr':>3} {'shp':>3} {'sub':>3} "
            f"{'steps/s':>12} {'physics/s':>12} {'ceiling/s':>12} {'ratio':>6} {'path':<13} "
            f"{'compile s':>9} {'B/sim':>9}")
    print(head)
    print("-" * len(head))
    for r in results:
        if "error" in r:
            print(f"{r['backend']:<7} {r['kind']:<7} {r['sims']:>6}  error: {r['error'][:80]}")
            continue
        num = lambda k, f="{:,.0f}": f.format(r[k]) if r.get(k) is not None else "-"
        r = {**r, "bytes_per_sim": r.get("peak_bytes_per_sim", r.get("executable_bytes_per_sim")),
             "kind": r.get("loop", r["kind"])}
        print(f"{r['backend']:<7} {r['kind']:<7} {r['sims']:>6} {r.get('threads', '-'):>3} "
              f"{len(r['shapes']):>3} {r['substeps']:>3} {num('steps_per_second'):>12} "
              f"{num('physics_steps_per_second'):>12} {num('ceiling_steps_per_second'):>12} "
              f"{num('ratio', '{:.0%}'):>6} {r.get('ceiling_path', '-'):<13} "
              f"{num('compile_seconds', '{:.1f}'):>9} {num('bytes_per_sim'):>9}")
    print("steps: control steps (1/120 s) of one simulation, summed over simulations; "
          "physics = steps x substeps; B/sim: device memory per simulation (peak where JAX "
          "reports one, else the executable's needs)", flush=True)


def write_report(report: dict, path, final: bool = False):
    """Write the JSON to `path` (None: nowhere), whole or not at all; after every record too,
    so that a bench cut short keeps what it measured."""
    if not path:
        return
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    report["complete"] = final
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(report, indent=2) + "\n")
    tmp.replace(path)
    if final:
        log(f"wrote {path}")
