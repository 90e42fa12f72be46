"""scripts/launch_stats.py: the raw launches' free-flight ends and the aimed launches' crossings,
at a small count (the figures BENCHMARKS.md quotes are of 100,000 launches)."""

import re

from helpers import script_module


def test_raw_launches_split_as_documented_and_aimed_ones_cross_above_the_base(capsys):
    script_module("launch_stats").main(["--launches", "2000", "--seed", "0"])
    out = capsys.readouterr().out
    share = lambda label: float(re.search(re.escape(label) + r"\s*([\d.]+)%", out).group(1))
    reach, walls, goal = (share(label) for label in (
        "reach the target wall in free flight:", "hit the ceiling or floor first:",
        "hit the goal box first:"))
    assert abs(reach + walls + goal - 100) < 0.2
    # BENCHMARKS.md, 100,000 launches: 33.7 %, 49.4 %, 16.9 % (at 2,000 one standard error is
    # about 1.1 points).
    assert abs(reach - 33.7) < 4 and abs(walls - 49.4) < 4 and abs(goal - 16.9) < 4
    # Each side's shares are of half the launches: their mean is the whole's.
    sides = [tuple(map(float, m)) for m in
             re.findall(r"reach ([\d.]+)%, ceiling/floor ([\d.]+)%", out)]
    assert len(sides) == 2
    assert abs(sum(s[0] for s in sides) / 2 - reach) < 3
    crossing = re.search(r"seconds after the launch: (.*)", out).group(1).split()
    assert len(crossing) == 5 and [float(t) for t in crossing] == sorted(float(t) for t in crossing)
    assert 0 < float(crossing[0]) and float(crossing[-1]) < 5       # seconds, within an episode
    above = float(re.search(r"above it: ([\d.]+)%", out).group(1))
    assert 50 < above < 100                                         # launches aimed at the wall
