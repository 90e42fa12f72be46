"""The population axis shards over devices: 4 forced host devices give the same results as one."""

import json
import os
import pathlib
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow   # a subprocess that compiles MJX episodes on 4 devices

ROOT = pathlib.Path(__file__).resolve().parent.parent

SCRIPT = r"""
import json, jax, jax.numpy as jnp, numpy as np
from shaper import policy as policy_lib, rules, scene, scoring
from shaper.sim import mjx as sim_mjx
assert len(jax.devices()) == 4, jax.devices()
scn = scene.load(shapes=("arrow",))
pc = policy_lib.PolicyConfig()
genomes = policy_lib.init_population(pc, jax.random.key(3), 4)
keys = jax.random.split(jax.random.key(4), 2)
out = {}
for n in (4, 1):
    backend = sim_mjx.MjxBackend(scn, rules.RulesConfig(), mesh=sim_mjx.population_mesh(jax.devices()[:n]))
    result = backend.run(policy_lib.make_policy(pc), genomes, keys, 60)
    out[n] = {"score": np.asarray(result.score(scoring.table_weights("contact"))).tolist(),
              "counts": np.asarray(result.counts).tolist(),
              "devices": len(result.counts.sharding.device_set)}
print(json.dumps(out))
"""


def test_four_devices_same_as_one():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=1200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["4"]["devices"] == 4 and out["1"]["devices"] == 1
    assert out["4"]["score"] == out["1"]["score"]
    assert out["4"]["counts"] == out["1"]["counts"]
