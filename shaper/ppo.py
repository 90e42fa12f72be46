"""PPO through Brax on the environment (shaper.env): the gradient baseline beside evolution.

Needs the `rl` extra (`pip install -e '.[rl]'`: brax). A run directory in rundir's format,
written through its functions (PPORun), so that evaluate.py, render.py, view.py, results.py
and plot.py read it as they read evolve.py's; each evaluation is one "generation":
  config.json                     every setting (PPOConfig: its own, and the stages' nested;
                                  "trainer": "ppo", so that evolve.py --resume refuses it)
  metrics.csv                     one row per evaluation (Brax's, on fresh episodes, with the
                                  deterministic policy): env steps, wall seconds, eval reward,
                                  flights, outcome shares, events per episode
  checkpoints/latest.{npz,json}   the policy at the last evaluation
  checkpoints/gen_NNNNN.{npz,json} the policy at evaluation NNNNN (runs before issue 39:
                                  eval_NNN, which load the same)
  checkpoints/best.{npz,json}     the policy at the evaluation of the highest eval reward so far
                                  (Brax's own evaluation episodes, from training's keys: not
                                  the held-out flights, so choosing by it is fair)
  champion.{npz,json}             the policy at the end
  run.lock                        rundir.RunLock, held by the one process writing the run

Every .json (checkpoints.save_genome) names a RunConfig whose network is "brax_ppo"
(policy.NETWORKS) and every .npz one genome of that network (Brax's policy MLP and its
observation normalizer, flattened), so `checkpoints.load_champion` replays any of them like an
evolved champion. A run is not resumable (Brax's trainer keeps its optimizer state to itself):
a directory that holds one is refused, by ppo.py and by evolve.py --resume alike.

Steps: `steps` counts the control steps PPO's rollouts simulate (Brax's num_timesteps,
rounded up to whole training epochs); the evaluations' episodes come on top (in metrics.csv,
`eval_steps`). Evolution's simulated steps are population x episodes x episode steps a
generation (training.Trainer.steps_per_generation): the budget the two are compared on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import pathlib
import time

import numpy as np

from shaper import policy as policy_lib
from shaper import checkpoints, files, rundir, scoring
from shaper import rules as rules_lib
from shaper import scene as scene_lib
from shaper.files import PPO_TRAINER
from shaper.metrics import append_metrics, start_metrics
from shaper.settings import (RunConfig, UsageError, check_setting, declaration, replace_staged,
                             setting_name)
from shaper.usage import Range, check_settings, setting


# Brax's PPO policy MLP (its defaults: 32x4, swish), as the policy stage declares a network.
PPO_POLICY = policy_lib.PolicySettings(hidden=(32, 32, 32, 32), activation="swish", biases=True,
                                       network="brax_ppo")
# The stages a PPO run shares with evolution's (settings.STAGES), nested in PPOConfig as in
# RunConfig: each declares and checks its own settings.
STAGES = {"physics": scene_lib.Physics, "rules": rules_lib.RulesConfig,
          "policy": policy_lib.PolicySettings}


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """Every setting of a PPO run: its own (the budget, Brax's PPO's numbers, the evaluations)
    and, nested, the stages' it shares with evolution's RunConfig: the scene's physics, the
    episode rules and the policy network (Brax's MLP, network "brax_ppo"). Defaults: the GPU
    size (see PRESETS)."""

    # Each of PPO's own settings declared once (usage.setting), as the stages declare theirs.
    steps: int = setting(100_000_000, Range(1, integer=True),
                         "control steps of PPO's training rollouts: the budget (Brax's "
                         "num_timesteps)")
    num_envs: int = setting(4096, Range(1, integer=True), "environments stepped in parallel")
    # 10 s, as evolution's cpu preset and the held-out evaluation
    episode_steps: int = setting(1200, declaration("episode_steps").metadata["range"],
                                 "control steps per episode (120 a second)")
    table: str = setting("defend", choices=tuple(scoring.TABLES),
                         help="score table of the reward")
    value_hidden: tuple = setting((256, 256, 256, 256, 256), Range(1, integer=True),
                                  "value network hidden layers, e.g. 256/256")
    learning_rate: float = setting(3e-4, Range(0, open_low=True), "Adam's step size")
    entropy_cost: float = setting(1e-2, Range(0), "weight of the entropy bonus")
    discounting: float = setting(0.99, Range(0, 1), "the reward's discount per step")
    gae_lambda: float = setting(0.95, Range(0, 1), "GAE's lambda")
    clipping_epsilon: float = setting(0.2, Range(0), "PPO's ratio clipping")
    max_grad_norm: float = setting(1.0, Range(0, open_low=True), "gradient norm clipping")
    unroll_length: int = setting(20, Range(1, integer=True), "steps of each rollout")
    batch_size: int = setting(256, Range(1, integer=True), "rollouts per minibatch")
    num_minibatches: int = setting(16, Range(1, integer=True), "minibatches per update")
    num_updates_per_batch: int = setting(4, Range(1, integer=True), "SGD passes over each batch")
    # A target-wall flight under 'defend' is -1.
    reward_scaling: float = setting(1.0 / 500, Range(0, open_low=True),
                                    "reward multiplier inside PPO's loss")
    normalize_observations: bool = setting(True, help="normalise the observations by their "
                                                      "running mean and std")
    evals: int = setting(20, Range(2, integer=True, note="one before training, one or more after"),
                         "evaluations (Brax's num_evals; the first is before training): "
                         "metrics.csv rows")
    eval_envs: int = setting(256, Range(1, integer=True), "episodes per evaluation")
    seed: int = setting(0, declaration("seed").metadata["range"], "the run's random seed")
    physics: scene_lib.Physics = scene_lib.Physics()
    rules: rules_lib.RulesConfig = rules_lib.RulesConfig()
    policy: policy_lib.PolicySettings = PPO_POLICY

    def __post_init__(self):
        need = functools.partial(check_setting, self, flag="")
        check_settings(self, error=UsageError)
        for stage, cls in STAGES.items():
            if not isinstance(getattr(self, stage), cls):
                raise UsageError(f"{stage}={getattr(self, stage)!r}: must be a "
                                 f"{cls.__module__}.{cls.__name__}")
        if self.policy.network != "brax_ppo":
            raise UsageError(f"policy.network={self.policy.network!r}: PPO trains Brax's MLP, "
                             "network 'brax_ppo'")
        need(self.batch_size * self.num_minibatches % self.num_envs == 0, "num_envs",
             f"must divide batch-size x num-minibatches ({self.batch_size * self.num_minibatches}): "
             "Brax's PPO splits the envs' rollouts into the minibatches")
        need(bool(self.value_hidden), "value_hidden", "give layer sizes >= 1")
        try:
            self.policy_run_config()   # the run's checks, and the links between the stages
        except ValueError as e:
            raise UsageError(str(e)) from None

    def env_config(self):
        from shaper.env import EnvConfig
        return EnvConfig(episode_steps=self.episode_steps, table=self.table,
                         physics=self.physics, rules=self.rules)

    def policy_run_config(self) -> RunConfig:
        """The settings that replay the trained policy (a champion's "run"): the stages, the
        episode length and the seed; the evolution-only settings keep their defaults and mean
        nothing here."""
        run = RunConfig.of(episode_steps=self.episode_steps, curriculum="single",
                           single_table=self.table, seed=self.seed)
        return dataclasses.replace(run, physics=self.physics, rules=self.rules, policy=self.policy)

    @property
    def steps_per_update(self) -> int:
        """Control steps simulated per PPO update (Brax's env_step_per_training_step)."""
        return self.batch_size * self.unroll_length * self.num_minibatches

    # ------------------------------------------------------------------ by name
    def replace(self, **settings) -> "PPOConfig":
        """This config with `settings` changed: its own by name, the stages' by their dotted
        ('physics.substeps') or short ('substeps', as evolve.py's flags) names. UsageError
        names a bad one."""
        return replace_staged(self, settings, setting_key)

    def get(self, name: str):
        """A setting's value by name (as replace takes them)."""
        stage, field = setting_key(name)
        return getattr(getattr(self, stage), field) if stage else getattr(self, field)

    # ------------------------------------------------------------------ config.json
    def to_json(self) -> dict:
        return {"trainer": PPO_TRAINER, **json.loads(json.dumps(dataclasses.asdict(self)))}

    @classmethod
    def from_json(cls, d: dict, replayed: RunConfig | None = None) -> "PPOConfig":
        """A PPO config.json's settings: the stages nested (since issue 39), or flat as
        before. A flat file names only the stage settings PPO had flags for; the rest ran with
        the defaults of its day, which the run's champion or checkpoints recorded: `replayed`,
        the RunConfig of one of them (read_config finds it), gives them, and without it a
        flat file is refused."""
        d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k != "trainer"}
        if any(isinstance(d.get(stage), dict) for stage in STAGES):
            nested = {stage: d.pop(stage, {}) for stage in STAGES}
            for stage, fields in nested.items():
                d.update({f"{stage}.{k}": tuple(v) if isinstance(v, list) else v
                          for k, v in fields.items()})
            return cls().replace(**d)
        if replayed is None:
            raise UsageError("a PPO config.json from before its settings were nested by stage "
                             "(physics, rules, policy) says too little of the physics it ran "
                             "with: read it with shaper.ppo.read_config(run_dir), which takes "
                             "the rest from the run's champion or latest checkpoint")
        return cls(physics=replayed.physics, rules=replayed.rules,
                   policy=replayed.policy).replace(**d)


OWN_SETTINGS = tuple(f.name for f in dataclasses.fields(PPOConfig) if f.name not in STAGES)


def setting_key(name: str) -> tuple:
    """(stage, field) of a PPO setting's name; stage "" for PPO's own. UsageError if it is
    not one."""
    key = name.strip().replace("-", "_")
    if key in OWN_SETTINGS:
        return "", key
    stage, field = "", ""
    with contextlib.suppress(UsageError):
        stage, _, field = setting_name(key).partition(".")
    if stage not in STAGES:
        raise UsageError(f"{name!r} is not a PPO setting: give one of {list(OWN_SETTINGS)} or a "
                         "physics, rules or policy setting (physics.gravity, rules.frame, "
                         "policy.hidden, or their short names)")
    return stage, field


PRESETS = {
    # One GPU: many environments, one rollout of 20 steps each per update (81,920 steps).
    "gpu": dict(),
    # A smoke run on a small CPU (MJX there steps about 1,000 control steps/s): minutes.
    "cpu": dict(steps=200_000, num_envs=64, batch_size=64, num_minibatches=4,
                value_hidden=(64, 64), evals=5, eval_envs=16),
}


def device_put_replicated(x, devices):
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
    """Give JAX back what Brax's trainer still calls (see device_put_replicated)."""
    import jax
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = device_put_replicated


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
                             policy_hidden_layer_sizes=tuple(config.policy.hidden),
                             value_hidden_layer_sizes=tuple(config.value_hidden),
                             activation=policy_lib.ACTIVATIONS[config.policy.activation])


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

METRICS = (["generation", "env_steps", "eval_steps", "wall_seconds", "elapsed_seconds",
            "eval_reward", "eval_reward_std", "flights"]
           + [f"share_{e}" for e in rules_lib.OUTCOMES + ("nan",)]
           + [f"n_{e}" for e in rules_lib.EVENTS] + ["training_sps", "eval_seconds"])
# What steps a PPO run's physics (sim.engine's record): shaper.env's episodes are MJX's.
ENGINE = {"backend": "mjx"}


def metric_row(index: int, step: int, metrics: dict, eval_steps: int, seconds: float,
               elapsed: float) -> dict:
    """One metrics.csv row (evaluation `index`: its "generation") from Brax's evaluation
    metrics: events are per episode (means over the evaluation's episodes), shares those of
    the flights the episodes completed."""
    per_episode = {e: float(metrics.get(f"eval/episode_{e}", math.nan)) for e in rules_lib.EVENTS}
    ends = rules_lib.OUTCOMES + ("nan",)
    flights = sum(per_episode[e] for e in ends)
    row = {"generation": index, "env_steps": int(step), "eval_steps": int(eval_steps),
           "wall_seconds": round(seconds, 3), "elapsed_seconds": round(elapsed, 3),
           "eval_reward": float(metrics.get("eval/episode_reward", math.nan)),
           "eval_reward_std": float(metrics.get("eval/episode_reward_std", math.nan)),
           "flights": flights}
    row.update({f"share_{e}": (per_episode[e] / flights if flights else math.nan) for e in ends})
    row.update({f"n_{e}": v for e, v in per_episode.items()})
    row["training_sps"] = float(metrics.get("training/sps", math.nan))
    row["eval_seconds"] = float(metrics.get("eval/epoch_eval_time", math.nan))
    return row


def prepare(out):
    """Refuse `out` unless it is new, empty or holds only a stale run.lock (rundir's checks,
    as for evolve.py): a PPO run is not resumed. Nothing is written."""
    out = pathlib.Path(out)
    if (out / "config.json").exists():
        raise UsageError(f"--out {str(out)!r} already holds a run, and a PPO run is not resumed "
                         "(Brax's trainer keeps its optimizer state to itself): choose a new --out")
    rundir.prepare_run_dir(out, None, resume=False)


def read_config(run_dir) -> PPOConfig:
    """The PPOConfig of a PPO run directory's config.json, nested or flat (PPOConfig.from_json:
    a flat one's stages come from the run's champion or latest checkpoint). UsageError naming
    the file where it is not a PPO run's or is damaged."""
    run_dir = pathlib.Path(run_dir)
    path = run_dir / "config.json"
    d = files.read_json(path, "run config")
    if not isinstance(d, dict) or not (d.get("trainer") == PPO_TRAINER or "num_envs" in d):
        raise UsageError(f"{str(path)!r} is not a PPO run's config (scripts/ppo.py)")
    replayed = None
    if not any(isinstance(d.get(stage), dict) for stage in STAGES):
        for name in ("champion.json", "checkpoints/latest.json"):
            if (run_dir / name).exists():
                meta = files.read_json(run_dir / name, "checkpoint")
                if isinstance(meta, dict) and "run" in meta:
                    replayed = files.read_config(run_dir / name, meta["run"])
                    break
    try:
        return PPOConfig.from_json(d, replayed)
    except UsageError as e:
        raise UsageError(f"{str(path)!r}: {e}") from None
    except (TypeError, ValueError, KeyError, AttributeError) as e:
        raise UsageError(f"{str(path)!r} is damaged: {e}") from None


class PPORun:
    """A PPO run's directory, in rundir's format (config.json, metrics.csv, checkpoints,
    champion, run.lock) and through its writers: each evaluation is a "generation" whose
    checkpoint (checkpoints/latest and gen_NNNNN, and best) holds the policy as one genome
    with the RunConfig that replays it, as a champion does.

    take() locks the directory (rundir.RunLock: a second writer, or a run already there, is
    refused); open() writes the config and the metrics header; record() each evaluation;
    finish() the champion; close() releases the lock."""

    def __init__(self, out, config: PPOConfig):
        self.out = pathlib.Path(out)
        self.config = config
        self.run_config = config.policy_run_config()
        self.ckpt_dir = self.out / "checkpoints"
        self.lock = rundir.RunLock(self.out)
        self.rows = []
        self.best = -math.inf
        self.last = None   # (genome, info) of the last evaluation

    def take(self):
        self.lock.acquire()
        try:
            prepare(self.out)   # again under the lock: a run that ended since is not overwritten
        except BaseException:
            self.lock.abandon()
            raise

    def open(self):
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        files.atomic_write(self.out / "config.json",
                           json.dumps(self.config.to_json(), indent=1).encode())
        start_metrics(self.out / "metrics.csv", METRICS)

    def save(self, path: pathlib.Path, genome, info: dict):
        checkpoints.save_genome(path, self.run_config, genome, trainer=PPO_TRAINER,
                                table=self.config.table, engine=ENGINE, **info)

    def record(self, step: int, metrics: dict, genome, seconds: float, elapsed: float) -> dict:
        """The metrics row of the evaluation at `step` (Brax's `metrics`), then its checkpoints
        (in that order, as rundir.RunDir.record). genome: the policy evaluated (genome_of)."""
        index = len(self.rows)
        row = metric_row(index, step, metrics,
                         self.config.eval_envs * self.config.episode_steps * (index + 1),
                         seconds, elapsed)
        append_metrics(self.out / "metrics.csv", METRICS, row)
        self.rows.append(row)
        info = {"generation": index, "env_steps": int(step), "score": row["eval_reward"]}
        self.save(self.ckpt_dir / checkpoints.checkpoint_name(index), genome, info)
        self.save(self.ckpt_dir / "latest", genome, info)
        if row["eval_reward"] > self.best:       # NaN never is
            self.best = row["eval_reward"]
            self.save(self.ckpt_dir / "best", genome, info)
        self.last = (genome, info)
        return row

    def finish(self):
        """champion.{npz,json}: the policy of the last evaluation."""
        genome, info = self.last
        self.save(self.out / "champion", genome, info)

    def close(self):
        self.lock.release()


def train(config: PPOConfig, out, progress: bool = True, log=None) -> dict:
    """Train PPO into run directory `out` (PPORun). Returns the last metrics row."""
    run = PPORun(out, config)
    run.take()
    try:
        import jax
        from brax.training.agents.ppo import train as ppo_train

        from shaper import env as env_lib

        _brax_compat()
        run.open()
        env = env_lib.ShaperEnv(config.env_config())
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=config.steps, unit="step", unit_scale=True, dynamic_ncols=True)
        t0 = time.perf_counter()
        state = {"last": t0, "params": {}, "metrics": {}}

        def flush(step):
            """Record the evaluation at `step` once Brax has handed over both its metrics and
            its params (it does so in either order)."""
            if step not in state["params"] or step not in state["metrics"]:
                return
            now = time.perf_counter()
            row = run.record(step, state["metrics"].pop(step), state["params"].pop(step),
                             now - state["last"], now - t0)
            state["last"] = now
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
        run.finish()
        return run.rows[-1]
    finally:
        run.close()
