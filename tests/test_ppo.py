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
from shaper import checkpoints, metrics, ppo, rules, rundir, scene  # noqa: E402
from shaper.checkpoints import load_champion  # noqa: E402
from shaper.settings import RunConfig, UsageError  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent / "scripts"))
import evaluate as evaluate_script  # noqa: E402
import evolve as evolve_script  # noqa: E402
import ppo as ppo_script  # noqa: E402

# A few steps of everything: 4 envs, 2 rollouts of 4 steps an update, 16-step episodes.
SMOKE = ["--preset", "cpu", "--steps", "64", "--num-envs", "4", "--batch-size", "4",
         "--num-minibatches", "2", "--unroll-length", "4", "--episode-steps", "16",
         "--hidden", "8/8", "--value-hidden", "8", "--evals", "2", "--eval-envs", "2",
         "--no-progress"]


@pytest.mark.slow
def test_policy_kind_is_brax_deterministic_policy():
    """The brax_ppo genome flies what Brax's own inference function does in deterministic
    mode (normalised inputs, tanh of the loc), times the joint-rate limit."""
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.ppo import networks as ppo_networks
    config = ppo.PPOConfig().replace(**ppo.PRESETS["cpu"], hidden=(16, 8))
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
    before = ppo.device_put_replicated(tree, devices)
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
    assert "not a run directory" in capsys.readouterr().err
    assert ppo_script.main(SMOKE + ["--frame", "sideways", "--out", str(tmp_path / "c")]) == 2
    assert "frame" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "c").exists()


def test_evolutions_inputs_reach_the_environment_and_the_replay():
    """PPO can see what the evolved champions see (the cannon's frame, inputs in [-1, 1]), and
    its champion replays with the same."""
    config = ppo.PPOConfig().replace(**ppo.PRESETS["cpu"], observation="sincos_intercept",
                                     frame="cannon", obs_scaling="metric")
    for rules_config in (config.env_config().rules, config.policy_run_config().rules):
        assert (rules_config.observation, rules_config.frame, rules_config.obs_scaling) == \
            ("sincos_intercept", "cannon", "metric")


# config.json as scripts/ppo.py wrote it before the stages' settings were nested (the cpu preset).
FLAT_CONFIG = {"steps": 200000, "num_envs": 64, "episode_steps": 1200, "table": "defend",
               "observation": "sincos", "frame": "cannon", "obs_scaling": "program", "substeps": 3,
               "gravity": 5.0, "max_joint_rate": 4.0, "hidden": [32, 32, 32, 32],
               "value_hidden": [64, 64], "activation": "swish", "learning_rate": 0.0003,
               "entropy_cost": 0.01, "discounting": 0.99, "gae_lambda": 0.95,
               "clipping_epsilon": 0.2, "max_grad_norm": 1.0, "unroll_length": 20,
               "batch_size": 64, "num_minibatches": 4, "num_updates_per_batch": 4,
               "reward_scaling": 0.002, "normalize_observations": True, "evals": 5,
               "eval_envs": 16, "seed": 0}


def test_config_nests_the_stages_and_reads_flat_files(tmp_path):
    """PPOConfig holds the stages' own configs (as RunConfig does), takes their settings by
    name, and round-trips config.json; a flat file of before takes what it lacks (here the
    servos' gain) from the run's champion, and without one is refused saying why."""
    config = ppo.PPOConfig().replace(substeps=4, frame="cannon", hidden=(16, 8),
                                     **{"physics.joint_gain": 0.25})
    assert config.physics == scene.Physics(substeps=4, joint_gain=0.25)
    assert (config.rules.frame, config.policy.hidden, config.policy.network) == \
        ("cannon", (16, 8), "brax_ppo")
    run = config.policy_run_config()
    assert (run.physics, run.rules, run.policy) == (config.physics, config.rules, config.policy)
    assert ppo.PPOConfig.from_json(json.loads(json.dumps(config.to_json()))) == config
    with pytest.raises(UsageError, match="not a PPO setting"):
        config.replace(population=8)
    with pytest.raises(UsageError, match="brax_ppo"):
        config.replace(network="paper")
    # A flat config.json of before, its champion's RunConfig with the physics that ran.
    (tmp_path / "config.json").write_text(json.dumps(FLAT_CONFIG))
    with pytest.raises(UsageError, match="before its settings were nested"):
        ppo.read_config(tmp_path)
    ran = RunConfig.of(joint_gain=1.0, substeps=3, frame="cannon", hidden=(32,) * 4,
                       activation="swish", biases=True, network="brax_ppo")
    (tmp_path / "champion.json").write_text(json.dumps({"trainer": "ppo", "run": ran.to_json()}))
    old = ppo.read_config(tmp_path)
    assert old.physics == ran.physics and old.rules.frame == "cannon"
    assert (old.steps, old.num_envs, old.value_hidden) == (200000, 64, (64, 64))
    assert old.policy == ppo.PPO_POLICY


def fake_ppo_run(out, config) -> ppo.PPORun:
    """A PPO run directory as ppo.train writes it (through ppo.PPORun), for two evaluations
    of a random policy: what Brax would hand over, without training."""
    run = ppo.PPORun(out, config)
    run.take()
    run.open()
    pc = config.policy_run_config().policy_config()
    genomes = np.asarray(policy_lib.init_population(pc, jax.random.key(0), 2))
    for i, (reward, wall) in enumerate(((-4.0, 2.0), (-1.0, 0.5))):
        metrics = {**{f"eval/episode_{e}": 0.0 for e in rules.EVENTS},
                   "eval/episode_reward": reward, "eval/episode_target_wall": wall,
                   "eval/episode_safe_wall": 1.0}
        run.record(64 * i, metrics, genomes[i], 1.0, 1.0 + i)
    run.finish()
    run.close()
    return run


def es_run(out) -> RunConfig:
    """An evolution run's champion as checkpoints.save_champion writes it (a random genome)."""
    out.mkdir()
    config = RunConfig.of(episode_steps=240)
    trainer = type("T", (), {"config": config, "backend": type("B", (), {"name": "cpu"})()})
    genome = policy_lib.init_population(config.policy_config(), jax.random.key(1), 1)[0]
    checkpoints.save_champion(out, trainer, genome, -2.0, 3, "defend")
    return config


SMALL_PPO = dict(**ppo.PRESETS["cpu"], hidden=(8,), episode_steps=240)


def test_a_ppo_run_directory_is_an_evolution_runs(tmp_path):
    """A PPO run writes rundir's format: the files an evolution run has, under the same names,
    its metrics rows by generation, its champion in save_champion's keys, each checkpoint one
    genome that load_champion replays with the run's stages."""
    config = ppo.PPOConfig().replace(**SMALL_PPO)
    out = tmp_path / "ppo"
    fake_ppo_run(out, config)
    files = {str(f.relative_to(out)) for f in out.rglob("*")}
    assert files >= {"config.json", "metrics.csv", "run.lock", "champion.json", "champion.npz",
                     "checkpoints", "checkpoints/latest.json", "checkpoints/latest.npz",
                     f"checkpoints/{checkpoints.checkpoint_name(1)}.json", "checkpoints/best.json"}
    assert not [f for f in files if f.endswith(".tmp")]
    assert ppo.read_config(out) == config
    rows = metrics.read_metrics(out / "metrics.csv")
    assert [int(r["generation"]) for r in rows] == [0, 1]
    assert float(rows[1]["share_target_wall"]) == pytest.approx(0.5 / 1.5)
    es_run(tmp_path / "es")
    ppo_meta = json.loads((out / "champion.json").read_text())
    assert set(json.loads((tmp_path / "es" / "champion.json").read_text())) <= set(ppo_meta)
    assert ppo_meta["generation"] == 1 and ppo_meta["score"] == -1.0
    assert json.loads((out / "checkpoints" / "best.json").read_text())["generation"] == 1
    genomes = []
    for checkpoint in (out, out / "checkpoints" / "gen_00000.json", out / "checkpoints" / "best.json"):
        champion = load_champion(checkpoint)
        assert champion.config == config.policy_run_config()
        genomes.append(champion.genome)
    assert not np.array_equal(genomes[0], genomes[1]) and np.array_equal(genomes[0], genomes[2])
    assert checkpoints.trained_so_far(out / "checkpoints" / "gen_00001.json") == {"steps": 64,
                                                                             "seconds": 2.0}


@pytest.mark.slow
def test_evaluate_holds_out_a_ppo_run_like_an_evolution_run(tmp_path):
    """evaluate.py --checkpoint RUN on a PPO run directory, as on an evolution run's."""
    fake_ppo_run(tmp_path / "ppo", ppo.PPOConfig().replace(**SMALL_PPO))
    es_run(tmp_path / "es")
    reports = {}
    for name in ("ppo", "es"):
        report = tmp_path / f"{name}.json"
        assert evaluate_script.main(["--checkpoint", str(tmp_path / name), "--flights", "4",
                                     "--random-genomes", "1", "--backend", "cpu", "--quiet",
                                     "--json", str(report)]) == 0
        reports[name] = json.loads(report.read_text())["policies"]
        assert set(reports[name]) >= {"champion", "random", "still"}
        assert reports[name]["champion"]["flights"] >= 1
    assert set(reports["ppo"]["champion"]) == set(reports["es"]["champion"])


def test_a_second_writer_and_a_resume_are_refused(tmp_path, capsys):
    """rundir's lock keeps a second writer out of a PPO run (before any training), a finished
    PPO run is not overwritten, and evolve.py --resume refuses it saying why."""
    out = tmp_path / "ppo"
    holder = rundir.RunLock(out)
    holder.acquire()
    try:
        assert ppo_script.main(SMOKE + ["--out", str(out)]) == 2
        assert "in use" in capsys.readouterr().err
        with pytest.raises(UsageError, match="in use"):
            ppo.train(ppo.PPOConfig().replace(**ppo.PRESETS["cpu"]), out, progress=False)
        assert [p.name for p in out.iterdir()] == ["run.lock"]
    finally:
        holder.release()
    fake_ppo_run(out, ppo.PPOConfig().replace(**SMALL_PPO))
    assert ppo_script.main(SMOKE + ["--out", str(out)]) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert evolve_script.main(["--resume", str(out), "--no-progress"]) == 2
    assert "PPO run" in capsys.readouterr().err


@pytest.mark.slow
def test_ppo_smoke_run_evaluates_like_a_champion(tmp_path):
    out = tmp_path / "ppo"
    assert ppo_script.main(SMOKE + ["--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["steps"] == 64 and config["num_envs"] == 4
    with open(out / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["generation"]) for r in rows] == [0, 1]
    assert int(rows[0]["env_steps"]) == 0 and int(rows[1]["env_steps"]) >= 64
    for name in ("champion", "checkpoints/latest", "checkpoints/gen_00001", "checkpoints/best"):
        assert (out / f"{name}.json").exists() and (out / f"{name}.npz").exists()
    # best: the evaluation of the highest eval reward (the first of equals), its genome that
    # evaluation's own
    rewards = [float(r["eval_reward"]) for r in rows]
    best = json.loads((out / "checkpoints" / "best.json").read_text())
    assert best["generation"] == rewards.index(max(rewards))
    assert best["score"] == max(rewards)
    np.testing.assert_array_equal(
        load_champion(out / "checkpoints" / "best.json").genome,
        load_champion(out / "checkpoints" / f"gen_{best['generation']:05d}.json").genome)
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
