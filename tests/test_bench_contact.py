"""scripts/bench_contact.py and shaper.bench.contact: times the contact tests on planar placements and compares a
version of the module against the mend, placement by placement."""

import pathlib

import numpy as np
import pytest

from shaper import scene as scene_lib
from shaper.bench import contact

from helpers import script_module

ROOT = pathlib.Path(__file__).resolve().parent.parent


def _load():
    return script_module("bench_contact")


def test_placements_are_planar_and_near_the_shape():
    shape, poly, cap, size = contact.placements(scene_lib.load(), 50, seed=0)
    assert set(shape) <= set(range(len(scene_lib.SHAPES)))
    assert np.all(poly[:, 1] == 0) and np.all(cap[:, 1] == 0)
    axis = cap[:, 3:].reshape(-1, 3, 3)[..., :, 2]
    assert np.abs(axis[:, 1]).max() < 1e-12
    # Each capsule's segment passes within 0.25 m (x and z) of the polygon's centre.
    t = np.clip(np.einsum("nd,nd->n", poly[:, :3] - cap[:, :3], axis), -size[:, 1], size[:, 1])
    nearest = cap[:, :3] + t[:, None] * axis
    assert np.linalg.norm(nearest - poly[:, :3], axis=-1).max() < 0.25 * np.sqrt(2) + 1e-9


@pytest.mark.slow
def test_the_mend_against_itself_agrees_everywhere(capsys):
    assert _load().main(["--placements", "64", "--repeats", "1",
                         "--against", str(ROOT / "shaper" / "sim" / "collision.py")]) == 0
    out = capsys.readouterr().out
    assert "mend" in out and "mjx_own" in out and "against" in out
    assert out.count("by over 1e-4 in 0,") == 3


def test_a_missing_module_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as e:
        _load().main(["--against", "/no/such/collision.py"])
    assert e.value.code == 2
    assert "/no/such/collision.py" in capsys.readouterr().err
