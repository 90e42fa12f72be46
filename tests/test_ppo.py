"""PPO through Brax (the rl extra): the network kind that replays it, a few-step training run,
and its checkpoint held out by evaluate.py like any champion. Skipped without brax."""

import csv
import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("brax.training.agents.ppo.train")

from shaper import policy as policy_lib  # noqa: E402
from shaper import ppo  # noqa: E402
from shaper.rundir import load_champion  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import evaluate as evaluate_script  # noqa: E402
import ppo as ppo_script  # noqa: E402

# A few steps of everything: 4 envs, 2 rollouts of 4 steps an update, 16-step episodes.
SMOKE = ["--preset", "cpu", "--steps", "64", "--num-envs", "4", "--batch-size", "4",
         "--num-minibatches", "2", "--unroll-length", "4", "--episode-steps", "16",
         "--hidden", "8/8", "--value-hidden", "8", "--evals", "2", "--eval-envs", "2",
         "--no-progress"]


def test_policy_kind_is_brax_deterministic_policy():
    """The brax_ppo genome flies what Brax's own inference function does in deterministic
    mode (normalised inputs, tanh of the loc), times the joint-rate limit."""
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.ppo import networks as ppo_networks
    config = ppo.PPOConfig(**ppo.PRESETS["cpu"], hidden=(16, 8))
    pc = config.policy_run_config().policy_config()
    nets = ppo.network_factory(config)(pc.inputs, 3,
                                       preprocess_observations_fn=running_statistics.normalize)
    params = (running_statistics.init_state(specs.Array((pc.inputs,), jnp.dtype("float32"))),
              nets.policy_network.init(jax.random.PRNGKey(1)),
              nets.value_network.init(jax.random.PRNGKey(2)))
    obs = jax.random.normal(jax.random.PRNGKey(3), (64, pc.inputs))
    params = (running_statistics.update(params[0], 0.1 * obs + 0.05),) + params[1:]
    action, _ = ppo_networks.make_inference_fn(nets)(params, deterministic=True)(
        obs, jax.random.PRNGKey(0))
    genome = ppo.genome_of(config, params)
    assert genome.shape == (pc.n_genes,)
    ours = jax.vmap(lambda o: policy_lib.make_policy(pc)(jnp.asarray(genome), o))(obs)
    np.testing.assert_allclose(np.asarray(ours), np.asarray(action) * pc.max_rate,
                               rtol=1e-6, atol=1e-6)
    assert float(jnp.abs(ours).max()) > 0.1        # not a trivially zero policy


def test_replicated_state_is_placed_as_after_a_training_epoch():
    """The stand-in for jax.device_put_replicated places what Brax hands its evaluator before
    training as Brax's pmapped epoch places it after: else Brax's jitted evaluation compiles
    anew at each of the first evaluations (35 s each on an H100)."""
    from brax.training.agents.ppo import train as ppo_train
    devices = jax.local_devices()[:1]
    tree = {"w": jnp.ones((3, 2)), "n": jnp.zeros(())}
    before = ppo._device_put_replicated(tree, devices)
    after = jax.pmap(lambda t: jax.tree.map(lambda x: x + 1, t),
                     axis_name=ppo_train._PMAP_AXIS_NAME)(before)
    unpmap = lambda t: jax.tree.map(lambda x: x.addressable_shards[0].data.squeeze(0), t)
    assert before["w"].sharding.mesh.axis_names == (ppo_train._PMAP_AXIS_NAME,)
    for b, a in zip(jax.tree.leaves(unpmap(before)), jax.tree.leaves(unpmap(after))):
        assert b.sharding == a.sharding
        assert b.shape == a.shape


def test_bad_settings_exit_2(tmp_path, capsys):
    assert ppo_script.main(SMOKE + ["--num-envs", "3", "--out", str(tmp_path / "a")]) == 2
    assert "num-envs" in capsys.readouterr().err
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "x").write_text("")
    assert ppo_script.main(SMOKE + ["--out", str(tmp_path / "b")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert ppo_script.main(SMOKE + ["--frame", "sideways", "--out", str(tmp_path / "c")]) == 2
    assert "frame" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


def test_evolutions_inputs_reach_the_environment_and_the_replay():
    """PPO can see what the evolved champions see (the cannon's frame, inputs in [-1, 1]), and
    its champion replays with the same."""
    config = ppo.PPOConfig(**ppo.PRESETS["cpu"], observation="sincos_intercept", frame="cannon",
                           obs_scaling="metric")
    for rules_config in (config.env_config().rules, config.policy_run_config().rules):
        assert (rules_config.observation, rules_config.frame, rules_config.obs_scaling) == \
            ("sincos_intercept", "cannon", "metric")


@pytest.mark.slow
def test_ppo_smoke_run_evaluates_like_a_champion(tmp_path):
    out = tmp_path / "ppo"
    assert ppo_script.main(SMOKE + ["--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["steps"] == 64 and config["num_envs"] == 4
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["eval"]) for r in rows] == [0, 1]
    assert int(rows[0]["env_steps"]) == 0 and int(rows[1]["env_steps"]) >= 64
    for name in ("champion", "checkpoints/latest", "checkpoints/eval_001", "checkpoints/best"):
        assert (out / f"{name}.json").exists() and (out / f"{name}.npz").exists()
    # best: the evaluation of the highest eval reward (the first of equals), its genome that
    # evaluation's own
    rewards = [float(r["eval_reward"]) for r in rows]
    best = json.loads((out / "checkpoints" / "best.json").read_text())
    assert best["generation"] == rewards.index(max(rewards))
    assert best["score"] == max(rewards)
    np.testing.assert_array_equal(
        load_champion(out / "checkpoints" / "best.json").genome,
        load_champion(out / "checkpoints" / f"eval_{best['generation']:03d}.json").genome)
    champion = load_champion(out)
    assert champion.config.policy.network == "brax_ppo"
    assert champion.genome.shape == (champion.config.policy_config().n_genes,)
    # evaluate.py --checkpoint RUN as for an evolved champion (longer episodes, so that
    # flights complete; few of them).
    report = tmp_path / "eval.json"
    assert evaluate_script.main(["--checkpoint", str(out), "--flights", "8", "--episode-steps", "240",
                              "--random-genomes", "1", "--quiet", "--json", str(report)]) == 0
    policies = json.loads(report.read_text())["policies"]
    assert set(policies) >= {"champion", "random", "still"}
    assert policies["champion"]["flights"] >= 1
