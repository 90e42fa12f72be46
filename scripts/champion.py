#!/usr/bin/env python3
"""Make one genome of a checkpoint a run directory's champion (champion.{npz,json}).

    python scripts/champion.py --checkpoint runs/x/checkpoints/gen_00200.json --genome mean \\
        --out runs/x                       # that generation's distribution mean is the champion

A run cut before its last generation has no champion file, and an evolution strategy's
distribution mean often flies better than the best agent the run's last generation sampled:
this writes the chosen genome where evaluate.py, render.py and view.py look for a champion,
with the settings that replay it and where it came from. An existing champion is kept unless
--replace is given.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

from shaper.usage import UsageError, script  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--checkpoint", required=True,
                   help="a run directory (its latest checkpoint), or a checkpoint .json")
    p.add_argument("--genome", choices=("best", "mean"), default="mean",
                   help="the checkpoint's best agent, or an evolution strategy's mean")
    p.add_argument("--out", required=True, help="the directory that gets champion.{npz,json}")
    p.add_argument("--replace", action="store_true", help="overwrite an existing champion")
    return p.parse_args(argv)


@script("champion.py")
def main(argv=None) -> int:
    args = parse_args(argv)
    from shaper import checkpoints
    checkpoint = pathlib.Path(args.checkpoint)
    if checkpoint.is_dir():
        checkpoint = checkpoint / "checkpoints" / "latest.json"
    out = pathlib.Path(args.out)
    target = out / "champion.json"
    if target.exists() and not args.replace:
        raise UsageError(f"--out {str(out)!r} has a champion already ({target}): give --replace "
                         "to overwrite it, or another --out")
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {str(out)!r} is a file: give a directory")
    champion = checkpoints.load_champion(checkpoint, args.genome)
    out.mkdir(parents=True, exist_ok=True)
    checkpoints.save_genome(out / "champion", champion.config, champion.genome,
                       generation=champion.generation, table=champion.table,
                       chosen=args.genome, source=str(checkpoint))
    print(f"{target}: the {args.genome} genome of {checkpoint} (generation "
          f"{champion.generation}, table {champion.table})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
