"""A run's settings: RunConfig (every setting, checked), its presets, and UsageError.

Everything below scripts/ that reads or checks settings imports this module; none of it needs
the trainer."""

from __future__ import annotations

import dataclasses
import functools
import json

from shaper import policy as policy_lib
from shaper import rules
from shaper import scene as scene_lib
from shaper import sim
from shaper.evolve import curriculum as curriculum_lib
from shaper.evolve import ga as ga_lib
from shaper.evolve import strategies as strategies_lib

BACKENDS = sim.BACKENDS
CURRICULA = curriculum_lib.MODES


class UsageError(ValueError):
    """Bad settings or a bad run directory: the message names the value and what is valid."""


def check_setting(config, ok: bool, name: str, valid: str, flag: str = "--") -> None:
    """UsageError "<flag>name=value: valid" unless `ok`; the value is config's setting `name`."""
    if not ok:
        raise UsageError(f"{flag}{name.replace('_', '-')}={getattr(config, name)!r}: {valid}")


# The run's names of the stage settings whose stage names them otherwise.
STAGE_NAMES = {"mode": "curriculum", "plateau_window": "window", "base": "base_policy",
               "max_rate": "max_joint_rate"}


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Every setting of a training run: the run's own (generations, episodes, seed, backend,
    checkpoints) and the stages' (physics, rules, policy, strategy, curriculum), whose defaults
    and checks are the stages' own; the derived settings below make each stage's config, the
    links between them resolved there. Defaults: the paper's GA at its size."""

    population: int = ga_lib.GAConfig.population
    parents: int = ga_lib.GAConfig.parents
    generations: int = 700
    episode_steps: int = 7200
    episodes_per_agent: int = 1
    crossover: str = ga_lib.GAConfig.crossover
    mutation: str = ga_lib.GAConfig.mutation
    normalisation: str = ga_lib.GAConfig.normalisation
    eta0: float = ga_lib.GAConfig.eta0
    eta_decay: float = ga_lib.GAConfig.eta_decay
    eta_floor: float = ga_lib.GAConfig.eta_floor
    gamma0: float = ga_lib.GAConfig.gamma0
    gamma_decay: float = ga_lib.GAConfig.gamma_decay
    gamma_floor: float = ga_lib.GAConfig.gamma_floor
    strategy: str = "ga"
    curriculum: str = curriculum_lib.CurriculumConfig.mode   # plateau | schedule | single
    schedule: tuple = curriculum_lib.CurriculumConfig.schedule   # generations per milestone
    single_table: str = curriculum_lib.CurriculumConfig.single_table   # single mode's table
    window: int = curriculum_lib.CurriculumConfig.window   # the plateau rule's (milestones, mutation)
    seed: int = 0
    backend: str = "auto"
    threads: int = 0                       # cpu backend; 0: all cores
    substeps: int = scene_lib.Physics.substeps
    gravity: float = scene_lib.Physics.gravity
    max_joint_rate: float = scene_lib.Physics.max_joint_rate
    drag: float = scene_lib.Physics.drag              # the original's drag on flying polygons: 0.02
    spin_kept: float = scene_lib.Physics.spin_kept    # and its spin halving: 0.5
    shapes: tuple = scene_lib.Physics.shapes
    obs_scaling: str = rules.RulesConfig.obs_scaling
    observation: str = rules.RulesConfig.observation
    frame: str = rules.RulesConfig.frame
    count_per_step: bool = rules.RulesConfig.count_per_step
    # The episode rules' launches and scoring (rules.RulesConfig); defaults: this re-creation's.
    cannon_side: str = rules.RulesConfig.cannon_side
    cannon_height: tuple = rules.RulesConfig.cannon_height
    aim_at_target: bool = rules.RulesConfig.aim_at_target
    whole_degrees: bool = rules.RulesConfig.whole_degrees
    flight_timeout: float = rules.RulesConfig.flight_timeout
    contact_dv: float = rules.RulesConfig.contact_dv
    continuing: tuple = rules.RulesConfig.continuing
    goal: str = rules.RulesConfig.goal
    hidden: tuple = policy_lib.PolicyConfig.hidden
    activation: str = policy_lib.PolicyConfig.activation
    biases: bool = policy_lib.PolicyConfig.biases
    # "paper": the evolved network; "brax_ppo": Brax's PPO policy (scripts/ppo.py writes it
    # into its champions' settings, policy.NETWORKS)
    network: str = policy_lib.PolicyConfig.network
    base_policy: str = policy_lib.PolicyConfig.base   # "interceptor": a residual policy
    command: str = policy_lib.PolicyConfig.command   # "world_angle": the original's controller
    output_scale: float = 0.0              # rad/s per unit of network output; 0: max_joint_rate
    sigma: float = strategies_lib.ESConfig.sigma   # openes / cmaes / sep_cmaes
    learning_rate: float = strategies_lib.ESConfig.learning_rate   # openes
    checkpoint_every: int = 25

    def __post_init__(self):
        # The run's own settings, and the links between the stages' settings, are checked
        # here; every other setting is checked once, by its stage's config (built below).
        need = functools.partial(check_setting, self)
        for name in ("generations", "episode_steps", "episodes_per_agent", "checkpoint_every"):
            need(isinstance(getattr(self, name), int) and getattr(self, name) >= 1, name,
                 "must be an integer >= 1")
        need(isinstance(self.threads, int) and self.threads >= 0, "threads", "must be an integer >= 0 (0: all cores)")
        need(self.backend in BACKENDS, "backend", f"choose one of {BACKENDS}")
        need(self.strategy in strategies_lib.STRATEGIES, "strategy", f"choose one of {strategies_lib.STRATEGIES}")
        need(self.strategy != "openes" or self.population % 2 == 0, "population",
             "openes samples antithetic pairs: use an even population")
        need(self.single_table in rules.TABLES, "single_table", f"choose one of {tuple(rules.TABLES)}")
        need(self.output_scale >= 0, "output_scale", "must be >= 0 rad/s (0: the joint-rate limit)")
        try:
            rules_config = self.rules_config()
            need(self.base_policy != "interceptor" or policy_lib.interceptor_can_read(rules_config),
                 "base_policy", "the interceptor reads the predicted crossing: add --observation "
                 "intercept (or sincos_intercept)")
            self.physics(), self.curriculum_config(), self.policy_config(), self.strategy_config()
        except UsageError:
            raise
        except ValueError as e:   # a stage's "name=value: why", named as the run's flag
            name, _, rest = str(e).partition("=")
            raise UsageError(f"--{STAGE_NAMES.get(name, name).replace('_', '-')}={rest}") from None

    # ------------------------------------------------------------------ derived settings
    def physics(self) -> scene_lib.Physics:
        return scene_lib.Physics(substeps=self.substeps, gravity=self.gravity,
                                 max_joint_rate=self.max_joint_rate, drag=self.drag,
                                 spin_kept=self.spin_kept, shapes=tuple(self.shapes))

    def rules_config(self) -> rules.RulesConfig:
        return rules.RulesConfig(obs_scaling=self.obs_scaling, observation=self.observation,
                                 frame=self.frame,
                                 count_per_step=self.count_per_step, cannon_side=self.cannon_side,
                                 cannon_height=tuple(self.cannon_height),
                                 aim_at_target=self.aim_at_target, whole_degrees=self.whole_degrees,
                                 flight_timeout=self.flight_timeout, contact_dv=self.contact_dv,
                                 continuing=tuple(self.continuing), goal=self.goal)

    def policy_config(self) -> policy_lib.PolicyConfig:
        rules_config = self.rules_config()
        return policy_lib.PolicyConfig(hidden=tuple(self.hidden), activation=self.activation,
                                       biases=self.biases,
                                       output_scale=self.output_scale or self.max_joint_rate,
                                       max_rate=self.max_joint_rate,
                                       inputs=len(rules.observation_names(rules_config)),
                                       base=self.base_policy,
                                       base_rules=rules_config if self.base_policy != "none" else None,
                                       command=self.command,
                                       command_rules=rules_config if self.command != "rate" else None,
                                       network=self.network)

    def strategy_config(self):
        """The strategy's own settings: a GAConfig for the GA, an ESConfig for evosax's."""
        if self.strategy == "ga":
            return self.ga_config()
        return strategies_lib.ESConfig(population=self.population, sigma=self.sigma,
                                       learning_rate=self.learning_rate)

    def ga_config(self) -> ga_lib.GAConfig:
        return ga_lib.GAConfig(population=self.population, parents=self.parents,
                               crossover=self.crossover, mutation=self.mutation,
                               normalisation=self.normalisation,
                               eta0=self.eta0, eta_decay=self.eta_decay, eta_floor=self.eta_floor,
                               gamma0=self.gamma0, gamma_decay=self.gamma_decay,
                               gamma_floor=self.gamma_floor, plateau_window=self.window)

    def curriculum_config(self) -> curriculum_lib.CurriculumConfig:
        return curriculum_lib.CurriculumConfig(mode=self.curriculum, window=self.window,
                                               schedule=tuple(self.schedule),
                                               single_table=self.single_table)

    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_json(cls, d: dict) -> "RunConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise UsageError(f"config.json has unknown settings {sorted(unknown)}")
        d = dict(d)
        # Runs from before the setting had the paper's inputs (the default is now "sincos").
        # Settings added later are absent from older files: their defaults are what ran.
        d.setdefault("observation", "paper")
        for name in TUPLE_SETTINGS:
            if name in d:
                d[name] = tuple(d[name])
        return cls(**d)


# RunConfig's tuple settings (JSON has lists) and the type of their items (for --vary, --set).
TUPLE_SETTINGS = {"schedule": int, "hidden": int, "shapes": str, "cannon_height": float,
                  "continuing": str}


# Every stage setting of a run by its dotted name, stage.setting (the stage's own name for it):
# the RunConfig field it is. `--vary` and `--set` take these or the fields' own names.
SECTIONS = {
    "physics": {n: n for n in ("substeps", "gravity", "max_joint_rate", "drag", "spin_kept",
                               "shapes")},
    "rules": {n: n for n in ("obs_scaling", "observation", "frame", "count_per_step",
                             "cannon_side", "cannon_height", "aim_at_target", "whole_degrees",
                             "flight_timeout", "contact_dv", "continuing", "goal")},
    "policy": {"hidden": "hidden", "activation": "activation", "biases": "biases",
               "base": "base_policy", "output_scale": "output_scale", "command": "command",
               "network": "network"},
    "strategy": {"name": "strategy", **{n: n for n in (
        "population", "parents", "crossover", "mutation", "normalisation", "eta0", "eta_decay", "eta_floor",
        "gamma0", "gamma_decay", "gamma_floor", "sigma", "learning_rate")}},
    "curriculum": {"mode": "curriculum", "schedule": "schedule", "single_table": "single_table",
                   "window": "window"},
}


def setting_name(name: str) -> str:
    """The RunConfig field of a setting's name: a field's own ('eta0', 'max-joint-rate') or a
    dotted one ('strategy.eta0', 'curriculum.mode'). UsageError naming the valid ones."""
    fields = {f.name for f in dataclasses.fields(RunConfig)}
    stage, dot, rest = name.strip().replace("-", "_").partition(".")
    if dot and rest in SECTIONS.get(stage, {}):
        return SECTIONS[stage][rest]
    if not dot and stage in fields:
        return stage
    dotted = [f"{st}.{n}" for st, names in SECTIONS.items() for n in names]
    raise UsageError(f"{name!r} is not a setting: give one of {dotted} or a run setting "
                     f"({sorted(fields - set().union(*[set(v.values()) for v in SECTIONS.values()]))})")


def parse_value(field: str, text: str):
    """A setting's value from text, of the RunConfig field's type (tuples split on '/':
    'schedule=300/300/100'). ValueError if it is not one."""
    default = next(f.default for f in dataclasses.fields(RunConfig) if f.name == field)
    if isinstance(default, bool):
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(text)
        return text.lower() in ("true", "1")
    if isinstance(default, tuple):
        return tuple(TUPLE_SETTINGS.get(field, int)(x) for x in text.split("/") if x)
    return type(default)(text)


# Mutation gentler than the original's: its swap mutation shuffles 50-90 % of a child's genes,
# which makes every child a random network; a 1-5 % swap plus uniform noise of 0.02-0.1
# lets children inherit. Measured on the cpu preset: see README.
GENTLE_MUTATION = dict(eta0=0.05, eta_decay=0.95, eta_floor=0.01, gamma0=0.1, gamma_decay=0.99,
                       gamma_floor=0.02)

# What defends, learned from scratch on a small CPU (RESULTS.md section 2c): OpenAI-ES on a
# tanh network that sees every flight from the left, inputs in [-1, 1], the 'defend' table.
# The bare run's on a CPU: about 7 minutes on 2 cores alone (RESULTS.md section 2d).
DEFEND = dict(population=64, parents=8, generations=150, episode_steps=600,
              episodes_per_agent=8, curriculum="single", single_table="defend",
              strategy="openes", sigma=0.1, learning_rate=0.05,
              observation="sincos_intercept", frame="cannon", obs_scaling="metric",
              activation="tanh", hidden=(32,), biases=True,
              # Unused by OpenAI-ES and one table; as the cpu preset's, so that this preset
              # is the run section 2c measured, setting for setting.
              window=50, schedule=(250, 250, 100), **GENTLE_MUTATION)

PRESETS = {
    # The paper: 16 agents, 6 parents, 700 generations of 7,200-step episodes, milestones in
    # the windows of its Figures 5-7.
    "paper": dict(population=16, parents=6, generations=700, episode_steps=7200,
                  episodes_per_agent=1, curriculum="schedule", schedule=(300, 300, 100),
                  observation="paper"),
    # A bare run on a small CPU: shorter episodes, a larger population, done in minutes.
    "cpu": dict(population=32, parents=8, generations=600, episode_steps=1200,
                episodes_per_agent=2, curriculum="schedule", schedule=(250, 250, 100), window=50,
                **GENTLE_MUTATION),
    # One GPU: DEFEND with 8x the agents (4,096 simulations a generation, where one card's
    # episodes run near their full rate: BENCHMARKS.md), for a less noisy gradient estimate
    # each generation, and a checkpoint every 10 generations for the curve. Not yet timed on
    # a GPU.
    "gpu": dict(DEFEND, population=512, parents=32, checkpoint_every=10),
    "defend": DEFEND,
    # The original pymunk program's rules as read in its code (../shared/reference), at the
    # paper's size, with its GA and its scores all at once (one table, 'all'). Its arrow alone,
    # from a cannon fixed at pixel (300, 325) firing right; whole-degree elevations with no
    # aiming filter; a hit is a velocity change over 0.25 m/s (its impulse 300 on mass 12),
    # counted at every control step (its physics step: 1/120 s); the safe wall and the cannon
    # score without ending the flight, a hit on a goal box side scores +300 and ends it; no
    # flight time-out; its drag and spin halving; the network's outputs as world-angle targets
    # at up to 1.2 rad/s; single-point crossover, swap mutation nudging the swapped genes by
    # [0, gamma), genes clipped to [-1, 1]. What differs from it: README, "--preset original".
    "original": dict(population=16, parents=6, generations=700, episode_steps=7200,
                     episodes_per_agent=1, curriculum="single", single_table="all",
                     observation="paper", shapes=("arrow",), cannon_side="left",
                     cannon_height=(rules.original_pixel(300, 325)[1],) * 2,
                     aim_at_target=False, whole_degrees=True, contact_dv=rules.impulse_dv(),
                     count_per_step=True, continuing=("safe_wall", "cannon"), goal="sides",
                     flight_timeout=0.0, drag=0.02, spin_kept=0.5, command="world_angle",
                     crossover="single_point", mutation="swap_up", normalisation="clip"),
}


# Settings that fix the model, the rules and the policy network: agents that differ in none of
# them can fly in one batch (a sweep's champions on held-out flights).
MODEL_SETTINGS = ("substeps", "gravity", "max_joint_rate", "drag", "spin_kept", "shapes",
                  "obs_scaling", "observation", "frame", "count_per_step", "cannon_side",
                  "cannon_height", "aim_at_target", "whole_degrees", "flight_timeout", "contact_dv",
                  "continuing", "goal", "hidden", "activation", "biases", "network", "base_policy",
                  "output_scale", "command")
# And runs stepped together (a sweep) must share the backend and the shape of the batched call too.
SHARED_SETTINGS = ("backend", "threads", *MODEL_SETTINGS, "episode_steps", "episodes_per_agent")


def first_difference(configs, settings=SHARED_SETTINGS):
    """(setting, one value, another) of the first of `settings` the RunConfigs disagree on,
    or None."""
    first = configs[0]
    for c in configs[1:]:
        for name in settings:
            if getattr(c, name) != getattr(first, name):
                return name, getattr(first, name), getattr(c, name)
    return None
