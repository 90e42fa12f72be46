"""A setting is declared once, in the stage that owns it (usage.setting), and every path reads
that declaration: evolve.py's flags and --help, config.json, --set, --vary and the checks."""

import json
import subprocess
import sys

from run_helpers import ROOT

# A fresh process (the settings' names are read once, at import) in which the physics stage
# declares one more numeric setting, `wind`, and nothing else changes.
ADDED_SETTING = """
import contextlib, dataclasses, io, json, sys
from shaper import scene, usage

@dataclasses.dataclass(frozen=True)
class Physics(scene.Physics):
    wind: float = usage.setting(1.5, usage.Range(0, 30, unit="m/s"), "a wind the test declares")

scene.Physics = Physics
sys.path.insert(0, "scripts")
import evolve
from shaper import settings, sweeps

def refused(make):
    try:
        make()
    except settings.UsageError as e:
        return str(e)
    return None

shown = io.StringIO()
with contextlib.redirect_stdout(shown), contextlib.suppress(SystemExit):
    evolve.parse_args(["--help"])
config = lambda *flags: evolve.build_config(evolve.parse_args(["--preset", "cpu", *flags]))[1]
written = settings.RunConfig.of(wind=2.5).to_json()
runs = sweeps.sweep_configs(settings.preset_config("cpu"), [0], [sweeps.parse_vary("wind=2,4")])
print(json.dumps({
    "help": " ".join(shown.getvalue().split()),
    "json": written["physics"].get("wind"),
    "json_back": settings.RunConfig.from_json(json.loads(json.dumps(written))).physics.wind,
    "flag": config("--wind", "3").physics.wind,
    "set": config("--set", "physics.wind=3.5").physics.wind,
    "set_short": config("--set", "wind=4.5").physics.wind,
    "vary": sorted(c.physics.wind for c in runs.values()),
    "too_big": refused(lambda: config("--wind", "50")),
    "nan_set": refused(lambda: config("--set", "wind=nan")),
    "inf": refused(lambda: settings.RunConfig.of(wind=float("inf"))),
    "vary_bad": refused(lambda: sweeps.sweep_configs(settings.preset_config("cpu"), [0],
                                                     [sweeps.parse_vary("wind=2,-1")])),
}))
"""


def test_a_setting_added_to_a_stage_is_one_declaration():
    done = subprocess.run([sys.executable, "-c", ADDED_SETTING], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    got = json.loads(done.stdout.splitlines()[-1])
    # evolve.py --help: its flag, its type, its help and its default.
    assert "--wind FLOAT a wind the test declares (default: 1.5)" in got["help"]
    # config.json writes it in its stage and reads it back.
    assert got["json"] == 2.5 and got["json_back"] == 2.5
    # Its flag, --set (dotted or short) and --vary give it, of its type.
    assert (got["flag"], got["set"], got["set_short"]) == (3.0, 3.5, 4.5)
    assert got["vary"] == [2.0, 4.0]
    # And its Range refuses what it does not hold, naming the value and the valid range.
    valid = "must be in [0, 30] m/s"
    assert got["too_big"] == f"--wind=50.0: {valid}"
    assert got["nan_set"] == f"--wind=nan: {valid}"
    assert got["inf"] == f"--wind=inf: {valid}"
    assert got["vary_bad"].endswith(f"--wind=-1.0: {valid}"), got["vary_bad"]
