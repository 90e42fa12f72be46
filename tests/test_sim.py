"""The backend seam: one factory, and episodes that are the counts of a run."""

import jax
import numpy as np
import pytest

from shaper import policy as policy_lib
from shaper import rules, scene, sim
from shaper.sim.cpu import CpuBackend


def test_factory_builds_the_named_backend_and_names_the_valid_ones():
    backend = sim.make_backend("cpu", scene.load(shapes=("arrow",)), rules.RulesConfig(), threads=1)
    assert isinstance(backend, CpuBackend) and backend.threads == 1 and not backend.traceable
    assert sim.resolve("auto") == ("mjx" if sim.gpu_available() else "cpu")
    with pytest.raises(ValueError, match="backend='tpu'.*auto"):
        sim.make_backend("tpu", backend.scene, rules.RulesConfig())


def test_episodes_are_the_counts_of_a_run():
    backend = sim.make_backend("cpu", scene.load(shapes=("arrow",)), rules.RulesConfig())
    pc = policy_lib.PolicyConfig()
    params = policy_lib.init_population(pc, jax.random.key(0), 2)
    keys = jax.random.split(jax.random.key(1), 2)
    counts = backend.episodes(policy_lib.make_policy(pc), params, keys, 120)
    assert counts.shape == (2, 2, len(rules.EVENTS))
    result = backend.run(policy_lib.make_policy(pc), params, keys, 120)
    np.testing.assert_array_equal(np.asarray(counts), np.asarray(result.counts))
