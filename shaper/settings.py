"""A run's settings: RunConfig (every setting, checked), its presets, and UsageError.

Everything below scripts/ that reads or checks settings imports this module; none of it needs
the trainer."""

from __future__ import annotations

import dataclasses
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


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Every setting of a training run. Defaults: the paper's GA at its size."""

    population: int = 16
    parents: int = 6
    generations: int = 700
    episode_steps: int = 7200
    episodes_per_agent: int = 1
    crossover: str = "uniform"
    mutation: str = ga_lib.GAConfig.mutation
    eta0: float = ga_lib.GAConfig.eta0
    eta_decay: float = ga_lib.GAConfig.eta_decay
    eta_floor: float = ga_lib.GAConfig.eta_floor
    gamma0: float = ga_lib.GAConfig.gamma0
    gamma_decay: float = ga_lib.GAConfig.gamma_decay
    gamma_floor: float = ga_lib.GAConfig.gamma_floor
    strategy: str = "ga"
    curriculum: str = "plateau"            # plateau | schedule | single
    schedule: tuple = (300, 300, 100)      # generations per milestone, schedule mode
    single_table: str = "all"              # the table of single mode
    window: int = 100                      # the plateau rule's window (milestones and mutation)
    seed: int = 0
    backend: str = "auto"
    threads: int = 0                       # cpu backend; 0: all cores
    substeps: int = scene_lib.Physics.substeps
    gravity: float = scene_lib.Physics.gravity
    max_joint_rate: float = scene_lib.Physics.max_joint_rate
    obs_scaling: str = rules.RulesConfig.obs_scaling
    observation: str = rules.RulesConfig.observation
    frame: str = rules.RulesConfig.frame
    count_per_step: bool = False
    hidden: tuple = (100,)
    activation: str = "linear"
    biases: bool = False
    base_policy: str = "none"              # "interceptor": the network adds to the scripted one
    output_scale: float = 0.0              # rad/s per unit of network output; 0: max_joint_rate
    sigma: float = 0.1                     # openes / cmaes / sep_cmaes
    learning_rate: float = 0.05            # openes
    checkpoint_every: int = 25

    def __post_init__(self):
        def need(ok, name, valid):
            if not ok:
                raise UsageError(f"{name.replace('_', '-')}={getattr(self, name)!r}: {valid}")
        need(isinstance(self.population, int) and self.population >= 2, "population", "must be an integer >= 2")
        need(isinstance(self.parents, int) and 1 <= self.parents < self.population, "parents",
             f"must be an integer with 1 <= parents < population ({self.population})")
        need(isinstance(self.generations, int) and self.generations > 0, "generations", "must be an integer > 0")
        need(isinstance(self.episode_steps, int) and self.episode_steps > 0, "episode_steps", "must be an integer > 0")
        need(isinstance(self.episodes_per_agent, int) and self.episodes_per_agent > 0,
             "episodes_per_agent", "must be an integer > 0")
        need(self.crossover in ga_lib.CROSSOVERS, "crossover", f"choose one of {tuple(ga_lib.CROSSOVERS)}")
        need(self.strategy in strategies_lib.STRATEGIES, "strategy", f"choose one of {strategies_lib.STRATEGIES}")
        need(self.curriculum in CURRICULA, "curriculum", f"choose one of {CURRICULA}")
        need(self.backend in BACKENDS, "backend", f"choose one of {BACKENDS}")
        need(self.single_table in rules.TABLES, "single_table", f"choose one of {tuple(rules.TABLES)}")
        need(isinstance(self.window, int) and self.window >= 1, "window", "must be an integer >= 1")
        need(isinstance(self.threads, int) and self.threads >= 0, "threads", "must be an integer >= 0 (0: all cores)")
        need(isinstance(self.checkpoint_every, int) and self.checkpoint_every >= 1, "checkpoint_every",
             "must be an integer >= 1")
        need(self.strategy != "openes" or self.population % 2 == 0, "population",
             "openes samples antithetic pairs: use an even population")
        need(self.activation in policy_lib.ACTIVATIONS, "activation", f"choose one of {tuple(policy_lib.ACTIVATIONS)}")
        need(self.obs_scaling in ("program", "metric"), "obs_scaling", "choose 'program' or 'metric'")
        need(self.observation in rules.OBSERVATIONS, "observation", f"choose one of {tuple(rules.OBSERVATIONS)}")
        need(self.base_policy in policy_lib.BASES, "base_policy", f"choose one of {policy_lib.BASES}")
        need(self.frame in rules.FRAMES, "frame", f"choose one of {rules.FRAMES}")
        need(self.base_policy == "none" or policy_lib.interceptor_can_read(self.rules_config()),
             "base_policy", "the interceptor reads the predicted crossing: add --observation "
             "intercept (or sincos_intercept)")
        need(self.output_scale >= 0, "output_scale", "must be >= 0 rad/s (0: the joint-rate limit)")
        try:
            self.physics()
        except ValueError as e:   # Physics checks its own settings: name them as the flags
            name, _, rest = str(e).partition("=")
            raise UsageError(f"--{name.replace('_', '-')}={rest}") from None
        try:
            self.curriculum_config(), self.policy_config(), self.ga_config()
        except UsageError:
            raise
        except ValueError as e:
            raise UsageError(str(e)) from None

    # ------------------------------------------------------------------ derived settings
    def physics(self) -> scene_lib.Physics:
        return scene_lib.Physics(substeps=self.substeps, gravity=self.gravity,
                                 max_joint_rate=self.max_joint_rate)

    def rules_config(self) -> rules.RulesConfig:
        return rules.RulesConfig(obs_scaling=self.obs_scaling, observation=self.observation,
                                 frame=self.frame,
                                 count_per_step=self.count_per_step)

    def policy_config(self) -> policy_lib.PolicyConfig:
        rules_config = self.rules_config()
        return policy_lib.PolicyConfig(hidden=tuple(self.hidden), activation=self.activation,
                                       biases=self.biases,
                                       output_scale=self.output_scale or self.max_joint_rate,
                                       max_rate=self.max_joint_rate,
                                       inputs=len(rules.observation_names(rules_config)),
                                       base=self.base_policy,
                                       base_rules=rules_config if self.base_policy != "none" else None)

    def ga_config(self) -> ga_lib.GAConfig:
        return ga_lib.GAConfig(population=self.population, parents=self.parents,
                               crossover=self.crossover, mutation=self.mutation,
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
        d.setdefault("observation", "paper")
        for name in ("schedule", "hidden"):
            if name in d:
                d[name] = tuple(d[name])
        return cls(**d)


# Mutation gentler than the original's: its swap mutation shuffles 50-90 % of a child's genes,
# which makes every child a random network; a 1-5 % swap plus uniform noise of 0.02-0.1
# lets children inherit. Measured on the cpu preset: see README.
GENTLE_MUTATION = dict(eta0=0.05, eta_decay=0.95, eta_floor=0.01, gamma0=0.1, gamma_decay=0.99,
                       gamma_floor=0.02)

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
    # One GPU: many agents and episodes per generation.
    "gpu": dict(population=1024, parents=64, generations=200, episode_steps=7200,
                episodes_per_agent=4, curriculum="schedule", schedule=(80, 80, 40), window=20,
                **GENTLE_MUTATION),
}


# Settings that fix the model, the rules and the policy network: agents that differ in none of
# them can fly in one batch (a sweep's champions on held-out flights).
MODEL_SETTINGS = ("substeps", "gravity", "max_joint_rate", "obs_scaling", "observation", "frame",
                  "count_per_step", "hidden", "activation", "biases", "base_policy", "output_scale")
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
