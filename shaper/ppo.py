"""PPO through Brax on the environment (shaper.env): the gradient baseline beside evolution.

Needs the `rl` extra (`pip install -e '.[rl]'`: brax). A run directory, like evolve.py's:
  config.json                     every setting (PPOConfig)
  metrics.csv                     one row per evaluation (Brax's, on fresh episodes, with the
                                  deterministic policy): env steps, wall seconds, eval reward,
                                  flights, outcome shares, events per episode
  checkpoints/latest.{npz,json}   the policy at the last evaluation
  checkpoints/eval_NNN.{npz,json} the policy at evaluation NNN
  checkpoints/best.{npz,json}     the policy at the evaluation of the highest eval reward so far
                                  (Brax's own evaluation episodes, from training's keys: not
                                  the held-out flights, so choosing by it is fair)
  champion.{npz,json}             the policy at the end
  run.lock                        held by the process writing the run

Every .json names a RunConfig whose network is "brax_ppo" (policy.NETWORKS) and every .npz the
genome of that network (Brax's policy MLP and its observation normalizer, flattened), so
`rundir.load_champion` and with it evaluate.py, render.py and results.py replay a PPO policy
like an evolved champion. A run is not resumable (Brax's trainer keeps its optimizer state to
itself).

Steps: `steps` counts the control steps PPO's rollouts simulate (Brax's num_timesteps,
rounded up to whole training epochs); the evaluations' episodes come on top (in metrics.csv,
`eval_steps`). Evolution's simulated steps are population x episodes x episode steps a
generation (training.Trainer.steps_per_generation): the budget the two are compared on.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import pathlib
import time

import numpy as np

from shaper import policy as policy_lib
from shaper import rules, scoring
from shaper import scene as scene_lib
from shaper.rundir import LOCK_NAME, RunLock, atomic_write
from shaper.settings import RunConfig, UsageError, check_setting


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Every setting of a PPO run. Defaults: the GPU size (see PRESETS)."""

    steps: int = 100_000_000          # control steps of training rollouts (the budget)
    num_envs: int = 4096
    episode_steps: int = 1200         # 10 s, as evolution's cpu preset and the held-out evaluation
    table: str = "defend"             # the reward's score table
    observation: str = rules.RulesConfig.observation
    frame: str = rules.RulesConfig.frame               # "cannon": every flight seen from the left
    obs_scaling: str = rules.RulesConfig.obs_scaling   # "metric": inputs in [-1, 1]
    substeps: int = scene_lib.Physics.substeps
    gravity: float = scene_lib.Physics.gravity
    max_joint_rate: float = scene_lib.Physics.max_joint_rate
    hidden: tuple = (32, 32, 32, 32)  # the policy's hidden layers (Brax's default)
    value_hidden: tuple = (256, 256, 256, 256, 256)
    activation: str = "swish"
    learning_rate: float = 3e-4
    entropy_cost: float = 1e-2
    discounting: float = 0.99
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    max_grad_norm: float = 1.0
    unroll_length: int = 20
    batch_size: int = 256
    num_minibatches: int = 16
    num_updates_per_batch: int = 4
    reward_scaling: float = 1.0 / 500  # a target-wall flight under 'defend' is -1
    normalize_observations: bool = True
    evals: int = 20                   # Brax's num_evals: evaluations, the first before training
    eval_envs: int = 256              # episodes per evaluation
    seed: int = 0

    def __post_init__(self):
        need = functools.partial(check_setting, self, flag="")
        for name in ("steps", "num_envs", "episode_steps", "unroll_length", "batch_size",
                     "num_minibatches", "num_updates_per_batch", "eval_envs"):
            need(isinstance(getattr(self, name), int) and getattr(self, name) >= 1, name,
                 "must be an integer >= 1")
        need(isinstance(self.evals, int) and self.evals >= 2, "evals",
             "must be an integer >= 2 (one before training, one or more after)")
        need(self.table in scoring.TABLES, "table", f"choose one of {tuple(scoring.TABLES)}")
        need(self.observation in rules.OBSERVATIONS, "observation",
             f"choose one of {tuple(rules.OBSERVATIONS)}")
        need(self.activation in policy_lib.ACTIVATIONS, "activation",
             f"choose one of {tuple(policy_lib.ACTIVATIONS)}")
        need(self.batch_size * self.num_minibatches % self.num_envs == 0, "num_envs",
             f"must divide batch-size x num-minibatches ({self.batch_size * self.num_minibatches}): "
             "Brax's PPO splits the envs' rollouts into the minibatches")
        need(all(int(h) >= 1 for h in self.hidden) and self.hidden, "hidden", "give layer sizes >= 1")
        need(all(int(h) >= 1 for h in self.value_hidden) and self.value_hidden, "value_hidden",
             "give layer sizes >= 1")
        try:
            self.policy_run_config()   # the scene's, the rules' and the network's own checks
        except ValueError as e:
            raise UsageError(str(e)) from None

    @property
    def physics(self) -> scene_lib.Physics:
        return self.policy_run_config().physics

    @property
    def rules(self) -> rules.RulesConfig:
        return self.policy_run_config().rules

    def env_config(self):
        from shaper.env import EnvConfig
        return EnvConfig(episode_steps=self.episode_steps, table=self.table,
                         physics=self.physics, rules=self.rules)

    def policy_run_config(self) -> RunConfig:
        """The settings that replay the trained policy (a champion's "run"): the scene, the
        rules, the episode length and the network; the evolution-only settings keep their
        defaults and mean nothing here."""
        return RunConfig.of(episode_steps=self.episode_steps, substeps=self.substeps,
                            gravity=self.gravity, max_joint_rate=self.max_joint_rate,
                            observation=self.observation, frame=self.frame,
                            obs_scaling=self.obs_scaling, hidden=tuple(self.hidden),
                            activation=self.activation, biases=True, network="brax_ppo",
                            curriculum="single", single_table=self.table, seed=self.seed)

    @property
    def steps_per_update(self) -> int:
        """Control steps simulated per PPO update (Brax's env_step_per_training_step)."""
        return self.batch_size * self.unroll_length * self.num_minibatches

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_json(cls, d: dict) -> "PPOConfig":
        d = dict(d)
        for name in ("hidden", "value_hidden"):
            if name in d:
                d[name] = tuple(d[name])
        return cls(**d)


PRESETS = {
    # One GPU: many environments, one rollout of 20 steps each per update (81,920 steps).
    "gpu": dict(),
    # A smoke run on a small CPU (MJX there steps about 1,000 control steps/s): minutes.
    "cpu": dict(steps=200_000, num_envs=64, batch_size=64, num_minibatches=4,
                value_hidden=(64, 64), evals=5, eval_envs=16),
}


def _device_put_replicated(x, devices):
    """`jax.device_put_replicated`, removed from JAX's API in 0.10 and still called by Brax
    0.14.2's PPO trainer: the drop-in of JAX's pmap migration guide (a leading axis of
    len(devices), one slice per device). The mesh's axis is Brax's pmap axis, so that the
    parameters Brax hands its evaluator before training are placed as those after a training
    epoch: under another name each evaluation's placement differed from the last and Brax's
    jitted evaluation compiled again at each of the first four (its evaluations took 34-38 s
    each on an H100); now twice (its first two calls, as Brax's donated state settles)."""
    import jax
    import jax.numpy as jnp
    from brax.training.agents.ppo.train import _PMAP_AXIS_NAME as axis
    from jax.sharding import Mesh, NamedSharding, PartitionSpec
    sharding = NamedSharding(Mesh(np.array(devices), (axis,)), PartitionSpec(axis))
    return jax.tree.map(lambda v: jax.device_put(jnp.stack([jnp.asarray(v)] * len(devices)),
                                                 sharding), x)


def _brax_compat():
    """Give JAX back what Brax's trainer still calls (see _device_put_replicated)."""
    import jax
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = _device_put_replicated


def missing_brax() -> str | None:
    """Why Brax's PPO cannot be imported here, or None."""
    try:
        import brax.training.agents.ppo.train  # noqa: F401
    except ImportError as e:
        return f"{e}: install the rl extra, pip install -e '.[rl]'"
    return None


# ---------------------------------------------------------------------------- the network

def network_factory(config: PPOConfig):
    """Brax's PPO networks (tanh_normal policy) with this run's layers and activation."""
    from brax.training.agents.ppo import networks as ppo_networks
    return functools.partial(ppo_networks.make_ppo_networks,
                             policy_hidden_layer_sizes=tuple(config.hidden),
                             value_hidden_layer_sizes=tuple(config.value_hidden),
                             activation=policy_lib.ACTIVATIONS[config.activation])


def genome_of(config: PPOConfig, params) -> np.ndarray:
    """The genome (policy.PolicyConfig network "brax_ppo") of Brax's PPO params
    (normalizer state, policy params, value params): the observation's mean and std, then
    each Dense layer's kernel and bias. Without observation normalization the policy sees
    the raw observation: mean 0, std 1."""
    normalizer, policy_params = params[0], params[1]
    dense = policy_params["params"]
    layers = [(dense[f"hidden_{i}"]["kernel"], dense[f"hidden_{i}"]["bias"])
              for i in range(len(dense))]
    n = config.policy_run_config().policy_config().inputs
    mean, std = np.zeros(n), np.ones(n)
    if config.normalize_observations:
        mean, std = np.asarray(normalizer.mean), np.asarray(normalizer.std)
    return policy_lib.flatten(config.policy_run_config().policy_config(), layers, mean, std)


# ---------------------------------------------------------------------------- run directory

def save_policy(path: pathlib.Path, config: PPOConfig, genome, info: dict):
    """`path`.npz (the genome) and `path`.json (what replays it, the .json last)."""
    buf = io.BytesIO()
    np.savez(buf, genome=np.asarray(genome, np.float32))
    atomic_write(path.with_suffix(".npz"), buf.getvalue())
    meta = {"trainer": "ppo", "table": config.table, "run": config.policy_run_config().to_json(),
            "n_genes": int(np.size(genome)), "npz": path.with_suffix(".npz").name, **info}
    atomic_write(path.with_suffix(".json"), json.dumps(meta, indent=1).encode())


METRICS = (["eval", "env_steps", "eval_steps", "wall_seconds", "elapsed_seconds", "eval_reward",
            "eval_reward_std", "flights"] + [f"share_{e}" for e in rules.OUTCOMES + ("nan",)]
           + [f"n_{e}" for e in rules.EVENTS] + ["training_sps", "eval_seconds"])


def metric_row(index: int, step: int, metrics: dict, eval_steps: int, seconds: float,
               elapsed: float) -> dict:
    """One metrics.csv row from Brax's evaluation metrics: events are per episode (means over
    the evaluation's episodes), shares those of the flights the episodes completed."""
    per_episode = {e: float(metrics.get(f"eval/episode_{e}", math.nan)) for e in rules.EVENTS}
    ends = rules.OUTCOMES + ("nan",)
    flights = sum(per_episode[e] for e in ends)
    row = {"eval": index, "env_steps": int(step), "eval_steps": int(eval_steps),
           "wall_seconds": round(seconds, 3), "elapsed_seconds": round(elapsed, 3),
           "eval_reward": float(metrics.get("eval/episode_reward", math.nan)),
           "eval_reward_std": float(metrics.get("eval/episode_reward_std", math.nan)),
           "flights": flights}
    row.update({f"share_{e}": (per_episode[e] / flights if flights else math.nan) for e in ends})
    row.update({f"n_{e}": v for e, v in per_episode.items()})
    row["training_sps"] = float(metrics.get("training/sps", math.nan))
    row["eval_seconds"] = float(metrics.get("eval/epoch_eval_time", math.nan))
    return row


def prepare(out: pathlib.Path, config: PPOConfig):
    """Refuse a directory that holds anything but a stale run.lock; nothing is written."""
    if out.exists() and (not out.is_dir() or any(p.name != LOCK_NAME for p in out.iterdir())):
        raise UsageError(f"--out {str(out)!r} exists and is not empty: choose a new directory "
                         "(PPO runs are not resumed)")


def train(config: PPOConfig, out, progress: bool = True, log=None) -> dict:
    """Train PPO into run directory `out`. Returns the last metrics row."""
    import jax
    from brax.training.agents.ppo import train as ppo_train

    from shaper import env as env_lib

    _brax_compat()
    out = pathlib.Path(out)
    prepare(out, config)
    lock = RunLock(out)
    lock.acquire()
    try:
        (out / "checkpoints").mkdir(parents=True, exist_ok=True)
        atomic_write(out / "config.json", json.dumps(config.to_json(), indent=1).encode())
        with open(out / "metrics.csv", "w", newline="") as f:
            csv.DictWriter(f, fieldnames=METRICS).writeheader()
        env = env_lib.ShaperEnv(config.env_config())
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=config.steps, unit="step", unit_scale=True, dynamic_ncols=True)
        t0 = time.perf_counter()
        state = {"last": t0, "rows": [], "params": {}, "metrics": {}, "best": -math.inf}
        eval_steps = config.eval_envs * config.episode_steps

        def flush(step):
            """Write the row and the checkpoint of the evaluation at `step` once Brax has
            handed over both its metrics and its params (it does so in either order)."""
            if step not in state["params"] or step not in state["metrics"]:
                return
            now = time.perf_counter()
            index = len(state["rows"])
            row = metric_row(index, step, state["metrics"].pop(step), eval_steps * (index + 1),
                             now - state["last"], now - t0)
            state["last"] = now
            state["rows"].append(row)
            with open(out / "metrics.csv", "a", newline="") as f:
                csv.DictWriter(f, fieldnames=METRICS).writerow(row)
            genome = state["params"].pop(step)
            info = {"generation": index, "env_steps": int(step), "score": row["eval_reward"]}
            save_policy(out / "checkpoints" / f"eval_{index:03d}", config, genome, info)
            save_policy(out / "checkpoints" / "latest", config, genome, info)
            if row["eval_reward"] > state["best"]:       # NaN never is
                state["best"] = row["eval_reward"]
                save_policy(out / "checkpoints" / "best", config, genome, info)
            state["genome"], state["info"] = genome, info
            if bar is not None:
                bar.update(min(int(step), config.steps) - bar.n)
                bar.set_postfix_str(f"reward {row['eval_reward']:.0f}, target wall "
                                    f"{100 * row['share_target_wall']:.1f} %")
            if log:
                log(row)

        def progress_fn(step, metrics):
            state["metrics"][int(step)] = metrics
            flush(int(step))

        def policy_params_fn(step, make_policy, params):
            del make_policy
            state["params"][int(step)] = genome_of(config, jax.device_get(params))
            flush(int(step))

        ppo_train.train(
            environment=env, num_timesteps=config.steps, num_envs=config.num_envs,
            episode_length=config.episode_steps, wrap_env_fn=env_lib.wrap_for_brax_training,
            learning_rate=config.learning_rate, entropy_cost=config.entropy_cost,
            discounting=config.discounting, gae_lambda=config.gae_lambda,
            clipping_epsilon=config.clipping_epsilon, max_grad_norm=config.max_grad_norm,
            unroll_length=config.unroll_length, batch_size=config.batch_size,
            num_minibatches=config.num_minibatches,
            num_updates_per_batch=config.num_updates_per_batch,
            reward_scaling=config.reward_scaling,
            normalize_observations=config.normalize_observations,
            network_factory=network_factory(config), seed=config.seed,
            num_evals=config.evals, num_eval_envs=config.eval_envs, deterministic_eval=True,
            progress_fn=progress_fn, policy_params_fn=policy_params_fn)
        if bar is not None:
            bar.close()
        save_policy(out / "champion", config, state["genome"], state["info"])
        return state["rows"][-1]
    finally:
        lock.release()
