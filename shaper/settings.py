"""A run's settings: RunConfig (every setting, checked), its presets, and UsageError.

Everything below scripts/ that reads or checks settings imports this module; none of it needs
the trainer."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import json

from shaper import policy as policy_lib
from shaper import rules
from shaper import scene as scene_lib
from shaper import sim
from shaper.evolve import curriculum as curriculum_lib
from shaper.evolve import strategies as strategies_lib
from shaper.usage import Range, UsageError, check_settings, setting

BACKENDS = sim.BACKENDS
CURRICULA = curriculum_lib.MODES


def check_setting(config, ok: bool, name: str, valid: str, flag: str = "--") -> None:
    """UsageError "<flag>name=value: valid" unless `ok`; the value is config's setting `name`."""
    if not ok:
        raise UsageError(f"{flag}{name.replace('_', '-')}={getattr(config, name)!r}: {valid}")


# The stages whose settings make up a run's, each declared and checked in its own module.
STAGES = {"physics": scene_lib.Physics, "rules": rules.RulesConfig,
          "policy": policy_lib.PolicySettings, "strategy": strategies_lib.StrategyConfig,
          "curriculum": curriculum_lib.CurriculumConfig}
# A stage setting's short name (its flag, and its name in config.json files written before
# the settings were nested) is its own, except these.
SHORT_NAMES = {"strategy.name": "strategy", "curriculum.mode": "curriculum",
               "policy.base": "base_policy"}


# The genomes a checkpoint holds (checkpoints.load_champion): its best agent, or an evolution
# strategy's distribution mean.
GENOMES = ("best", "mean")

MAX_GENES = 1_000_000             # weights of one network
MAX_GENOME_BYTES = 16e9           # a population's genomes (float32)
MAX_SIMULATIONS = 2**20           # population x episodes per agent


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """A training run's settings: the run's own few (how long, how many episodes, the seed,
    the backend, checkpoints) and each stage's config (physics, rules, policy, strategy,
    curriculum), declared and checked in its stage. The links between stages (the policy's
    inputs and rate limit, the GA's plateau window, the curriculum's table, the interceptor's
    inputs) are resolved here, in policy_config and strategy_config. Defaults: the paper's GA
    at its size. Build one with `RunConfig.of(substeps=4, **{"strategy.eta0": 0.05})` or
    change one with `config.replace(...)`: settings by their dotted or short names."""

    # The run's own settings, each declared once (usage.setting), as every stage declares its
    # own. The upper bounds are far past any real run: a typo or a unit slip
    # (--episode-steps 1e9) is refused instead of hanging or filling the disk.
    generations: int = setting(700, Range(1, 10_000_000, integer=True), "generations to run")
    episode_steps: int = setting(7200, Range(1, 432_000, integer=True,
                                             note="control steps at 120 a second: up to an hour"),
                                 "control steps per episode (120 a second)")
    episodes_per_agent: int = setting(1, Range(1, 10_000, integer=True),
                                      "episodes each agent's score averages over")
    seed: int = setting(0, Range(0, 2**31 - 1, integer=True), "the run's random seed")
    backend: str = setting("auto", choices=BACKENDS, help="auto, mjx or cpu")
    threads: int = setting(0, Range(0, 4096, integer=True, note="0: all cores"),
                           "cpu backend threads (0: all cores)")
    checkpoint_every: int = setting(25, Range(1, integer=True), "generations between checkpoints")
    # A warm start: a fresh run's search starts from a trained genome (checkpoints.load_start)
    # instead of random ones, e.g. to go on training a champion under finer physics or longer
    # episodes, which a resume (the same settings) cannot. Read once, at the start: a resume
    # goes on from the run's own checkpoints.
    start_from: str | None = setting(None, help="start the search from this champion: a run "
                                     "directory, its champion.json or a checkpoint .json, of a "
                                     "run with this run's network (evolution strategies: as "
                                     "their mean; the GA: every agent)", metavar="PATH")
    start_genome: str = setting("best", choices=GENOMES,
                                help="which genome of --start-from: best (its champion, or a "
                                     "checkpoint's best agent) or mean (an evolution strategy's "
                                     "distribution mean)")
    # The champion at a run's end: an evolution strategy's distribution mean often flies
    # better than the best agent its last generation sampled (docs/champion-3substeps,
    # docs/goal-cpu), not always (the defend runs, RESULTS 2q): validation flights decide
    # (results.choose_champion, scripts/evolve.py).
    validation_flights: int = setting(0, Range(0, 100_000, integer=True, note="0: none"),
                                      "at the run's end an evolution strategy's best agent and "
                                      "distribution mean fly this many validation flights "
                                      "(seed 1), and the one with the higher mean episode score "
                                      "under the last table becomes champion.json (0: the best "
                                      "agent, unflown)")
    physics: scene_lib.Physics = scene_lib.Physics()
    rules: rules.RulesConfig = rules.RulesConfig()
    policy: policy_lib.PolicySettings = policy_lib.PolicySettings()
    strategy: strategies_lib.StrategyConfig = strategies_lib.StrategyConfig()
    curriculum: curriculum_lib.CurriculumConfig = curriculum_lib.CurriculumConfig()

    def __post_init__(self):
        # The run's own settings, and the links between the stages', are checked here; every
        # other setting was checked by its stage's config when that was made.
        check_settings(self, error=UsageError, flag="--")
        check_setting(self, self.start_from is None or (isinstance(self.start_from, str)
                                                        and self.start_from.strip() != ""),
                      "start_from", "give a path (a run directory, its champion.json or a "
                      "checkpoint .json) or none")
        check_setting(self, self.start_from is not None or self.start_genome == "best",
                      "start_genome", "it picks the genome of --start-from: give --start-from too")
        for stage, cls in STAGES.items():
            if not isinstance(getattr(self, stage), cls):
                raise UsageError(f"{stage}={getattr(self, stage)!r}: must be a {cls.__module__}.{cls.__name__}")
        if self.policy.base == "interceptor" and not policy_lib.interceptor_can_read(self.rules):
            raise UsageError(f"--base-policy={self.policy.base!r}: the interceptor reads the "
                             "predicted crossing: add --observation intercept (or sincos_intercept)")
        with flags_named("policy"):
            self.policy_config()
        self._check_sizes()
        with flags_named("strategy"):
            self.strategy_config()
        check_setting(self.strategy, self.strategy.final_learning_rate is None
                      or len(curriculum_lib.tables(self.curriculum)) > 1, "final_learning_rate",
                      "it is the last milestone's, and this run scores one table: give "
                      "--milestones A/B with --schedule (or --plateau), or none")

    def _check_sizes(self):
        """The sizes that multiply, refused with what they would take before any work: far past
        any real run (the paper's network has 3,100 weights; the gpu preset flies 4,096
        simulations a generation)."""
        genes, population = self.policy_config().n_genes, self.strategy.population
        if genes > MAX_GENES:
            raise UsageError(f"--hidden={'/'.join(map(str, self.policy.hidden))}: a network of "
                             f"{genes:,} weights, at most {MAX_GENES:,} (each checkpoint keeps 16 "
                             f"genomes: {16 * 4 * genes / 1e9:.1f} GB)")
        if population * genes * 4 > MAX_GENOME_BYTES:
            raise UsageError(f"--population={population} of {genes:,} weights: the population "
                             f"alone would take {population * genes * 4 / 1e9:.1f} GB, at most "
                             f"{MAX_GENOME_BYTES / 1e9:.0f} GB")
        simulations = population * self.episodes_per_agent
        if simulations > MAX_SIMULATIONS:
            raise UsageError(f"--population={population} x --episodes-per-agent="
                             f"{self.episodes_per_agent}: {simulations:,} simulations a generation, "
                             f"at most {MAX_SIMULATIONS:,}")

    # ------------------------------------------------------------------ the links
    def policy_config(self) -> policy_lib.PolicyConfig:
        """The policy's settings with the inputs of the rules' observation and the physics'
        joint-rate limit."""
        return policy_lib.PolicyConfig.of(self.policy, self.rules, self.physics.max_joint_rate)

    @property
    def steps_per_generation(self) -> int:
        """Control steps a generation simulates: population x episodes x episode steps (the
        budget evolution and PPO are compared on)."""
        return self.strategy.population * self.episodes_per_agent * self.episode_steps

    def strategy_config(self):
        """The strategy's own config (a GAConfig for the GA, an ESConfig for evosax's), with the
        curriculum's plateau window."""
        return self.strategy.resolve(plateau_window=self.curriculum.window)

    # ------------------------------------------------------------------ by name
    @classmethod
    def of(cls, **settings) -> "RunConfig":
        """RunConfig() with `settings`, by their dotted or short names."""
        return cls().replace(**settings)

    def replace(self, **settings) -> "RunConfig":
        """This config with `settings` changed, by their dotted ('physics.substeps') or short
        ('substeps') names; UsageError names a bad one, as its flag."""
        def key(name):
            stage, dot, field = setting_name(name).partition(".")
            return (stage, field) if dot else ("", stage)
        return replace_staged(self, settings, key)

    def get(self, name: str):
        """A setting's value by its dotted or short name."""
        stage, dot, field = setting_name(name).partition(".")
        return getattr(getattr(self, stage), field) if dot else getattr(self, stage)

    def flat(self) -> dict:
        """{dotted name: value} of every setting."""
        return {name: self.get(name) for name in NAMES}

    # ------------------------------------------------------------------ config.json
    def to_json(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_json(cls, d: dict) -> "RunConfig":
        """A config.json's settings: nested by stage, or flat by short names (the files written
        before the settings were nested: settings they lack have their defaults, which is what
        ran; but the physics of scene.PHYSICS_BEFORE, the defaults when they were written)."""
        d = dict(d)
        if not any(isinstance(d.get(stage), dict) for stage in STAGES):
            # Runs from before the setting had the paper's inputs (the default is now "sincos").
            d.setdefault("observation", "paper")
            d = {SHORT.get(k, k): v for k, v in d.items()}
        else:
            d = {**{k: v for k, v in d.items() if k not in STAGES},
                 **{f"{stage}.{k}": v for stage in STAGES for k, v in d.get(stage, {}).items()}}
        unknown = sorted(k for k in d if k not in NAMES)
        if unknown:
            raise UsageError(f"config.json has unknown settings {unknown}")
        # The physics defaults changed on 2026-12-21: what a file lacks ran with the old ones.
        for field, value in scene_lib.PHYSICS_BEFORE.items():
            d.setdefault(f"physics.{field}", value)
        return cls.of(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def short_name(name: str) -> str:
    """A setting's short name (its flag's, without the dashes) from its dotted one."""
    return SHORT_NAMES.get(name, name.partition(".")[2] or name)


def flag_of(name: str) -> str:
    """A setting's flag ('--max-joint-rate') from its dotted name."""
    return "--" + short_name(name).replace("_", "-")


def declaration(name: str, config=None) -> dataclasses.Field:
    """A setting's one declaration (the field usage.setting made, in the stage that owns it),
    by its dotted name in `config` (RunConfig, or another class of stages like it: PPOConfig)."""
    fields = {f.name: f for f in dataclasses.fields(RunConfig if config is None else config)}
    stage, dot, field = name.partition(".")
    if dot:   # the stage's default config is of its class
        fields = {f.name: f for f in dataclasses.fields(fields[stage].default)}
    return fields[field or stage]


RUN_SETTINGS = tuple(f.name for f in dataclasses.fields(RunConfig) if f.name not in STAGES)
# Every setting's dotted name (the run's own: plain), and every short name's dotted one.
NAMES = (*RUN_SETTINGS, *(f"{stage}.{f.name}" for stage, cls in STAGES.items()
                          for f in dataclasses.fields(cls)))
SHORT = {short_name(n): n for n in NAMES}
assert len(SHORT) == len(NAMES), "two stages' settings share a short name"


def replace_staged(config, settings: dict, key):
    """`config` (a dataclass of stage configs and settings of its own) with `settings`
    changed; key(name) gives (stage, field), stage "" for the config's own. Each stage is
    rebuilt once, its errors named as its flags."""
    own, staged = {}, {}
    for name, value in settings.items():
        stage, field = key(name)
        if stage:
            staged.setdefault(stage, {})[field] = value
        else:
            own[field] = value
    stages = {}
    for stage, fields in staged.items():
        with flags_named(stage):
            stages[stage] = dataclasses.replace(getattr(config, stage), **fields)
    return dataclasses.replace(config, **own, **stages)


@contextlib.contextmanager
def flags_named(stage: str):
    """Turns a stage config's ValueError "field=value: why" into the UsageError
    "--flag=value: why" of the run's setting (a stage's PolicyConfig and GAConfig name some
    links by their own names: max_rate, plateau_window)."""
    try:
        yield
    except UsageError:
        raise
    except ValueError as e:
        name, eq, rest = str(e).partition("=")
        dotted = f"{stage}.{name}"
        dotted = {"policy.max_rate": "physics.max_joint_rate",
                  "strategy.plateau_window": "curriculum.window"}.get(dotted, dotted)
        if eq and dotted in NAMES:
            raise UsageError(f"--{short_name(dotted).replace('_', '-')}={rest}") from None
        raise UsageError(f"{stage}: {e}") from None


def setting_name(name: str) -> str:
    """The dotted name of a setting named by it ('strategy.eta0', 'curriculum.mode') or by its
    short name ('eta0', 'max-joint-rate', 'curriculum'). UsageError naming the valid ones."""
    key = name.strip().replace("-", "_")
    if key in NAMES:
        return key
    if key in SHORT:
        return SHORT[key]
    raise UsageError(f"{name!r} is not a setting: give one of {[n for n in NAMES if '.' in n]} "
                     f"or a run setting ({list(RUN_SETTINGS)})")


def default_of(name: str):
    """A setting's default (RunConfig()'s)."""
    return RunConfig().get(name)


def parse_value(name: str, text: str):
    """A setting's value from text, of the type of its default (value_like); 'none' also
    for one whose declared Range is optional; the text itself for one whose default is None
    and has no Range (a path: start_from), or 'none'."""
    default, want = default_of(name), declaration(setting_name(name)).metadata.get("range")
    if default is None and want is None:   # a path, or none (start_from)
        return None if text.strip().lower() == "none" else text
    if want is not None and want.optional:
        if text.strip().lower() == "none":
            return None
        if default is None:
            default = 0 if want.integer else 0.0
    return value_like(default, text, name)


def flag_options(field: dataclasses.Field, shown: str | None = None) -> dict:
    """argparse's options of a setting's flag, read from its declaration (usage.setting): its
    help, with `shown` (what is used where the flag is not given); a metavar, its declared one
    or of its choices or its type; --x / --no-x for a boolean. The flag defaults to None (not
    given), its text taken as it comes (the scripts convert it by the setting's type,
    parse_value)."""
    meta, default = field.metadata, field.default
    help = meta.get("help", "") + (f" (default: {shown})" if shown is not None else "")
    options = {"default": None, "help": help.strip()}
    if isinstance(default, bool):
        return {**options, "action": argparse.BooleanOptionalAction}
    want = meta.get("range")
    if meta.get("metavar"):
        metavar = meta["metavar"]
    elif meta.get("choices"):
        metavar = "{" + ",".join(meta["choices"]) + "}"
    elif isinstance(default, tuple):
        item = {int: "INT", float: "FLOAT"}.get(type(default[0]) if default else str, "NAME")
        metavar = f"{item}/..."
    elif isinstance(default, int) or (want is not None and want.integer):
        metavar = "INT"
    elif isinstance(default, float) or want is not None:
        metavar = "FLOAT"
    else:
        metavar = "NAME"
    if want is not None and want.optional:
        metavar += "|none"
    return {**options, "metavar": metavar}


def value_like(default, text: str, name: str = "it"):
    """`text` as a value of the type of `default`: tuples split on '/' ('schedule=300/300/100',
    items of the default's items' type), booleans true/false/1/0, integers also as 1e8.
    ValueError if it is not one."""
    if isinstance(default, bool):
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(text)
        return text.lower() in ("true", "1")
    if isinstance(default, tuple):
        item = type(default[0]) if default else str
        return tuple(item(x) for x in text.split("/") if x)
    if isinstance(default, int) and "e" in text.lower():
        number = float(text)
        if number != int(number):
            raise ValueError(text)
        return int(number)
    if default is None:
        raise ValueError(f"{name} cannot be given as text")
    return type(default)(text)


# Mutation gentler than the original's: its swap mutation shuffles 50-90 % of a child's genes,
# which makes every child a random network; a 1-5 % swap plus uniform noise of 0.02-0.1
# lets children inherit. Measured on the cpu preset: docs/history.md.
GENTLE_MUTATION = dict(eta0=0.05, eta_decay=0.95, eta_floor=0.01, gamma0=0.1, gamma_decay=0.99,
                       gamma_floor=0.02)

# What defends, learned from scratch on a small CPU (docs/history.md, section 2c): OpenAI-ES on a
# tanh network that sees every flight from the left, inputs in [-1, 1], the 'defend' table.
# The bare run's on a CPU: about 7 minutes on 2 cores alone (docs/history.md, section 2d).
DEFEND = dict(population=64, parents=8, generations=150, episode_steps=600,
              episodes_per_agent=8, curriculum="single", single_table="defend",
              strategy="openes", sigma=0.1, learning_rate=0.05,
              observation="sincos_intercept", frame="cannon", obs_scaling="metric",
              activation="tanh", hidden=(32,), biases=True,
              # Unused by OpenAI-ES and one table; as the cpu preset's, so that this preset
              # is the run section 2c measured, setting for setting.
              window=50, schedule=(250, 250, 100), **GENTLE_MUTATION)

# The goal box as the aim (issue 37): DEFEND's search and network with the goal box's place
# among the inputs ('sincos_goal') and the 'goal' table, which pays most for the goal box and
# for each level of approach to its mouth after the arm struck the polygon. Its milestone
# curriculum, where asked for (--schedule), ends in the same table.
GOAL = dict(DEFEND, single_table="goal", observation="sincos_goal",
            milestones=("contact", "safe_wall", "goal"))

# The goal recipe in two stages, as one command (RESULTS 2u): the 'goal' table to find the box,
# then 'goal_strict' (the target wall at -2,000) at learning rate 0.01, Adam started afresh at
# the switch, to keep the flights off the target wall (RESULTS 2t's separate second stage).
GOAL_STRICT = dict(GOAL, curriculum="schedule", milestones=("goal", "goal_strict"),
                   final_learning_rate=0.01, validation_flights=1000)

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
    # each generation, and a checkpoint every 10 generations for the curve. On an H200: 5 min
    # 17 s, its champion at 0.8 % target wall held out; on an H100 268 s of generations, its
    # champion at 0.6 % (docs/history.md, section 2f).
    "gpu": dict(DEFEND, population=512, parents=32, checkpoint_every=10),
    "defend": DEFEND,
    # The goal box on a small CPU: GOAL for the 490 generations that fill 30 minutes of a
    # 2-core machine (1,745 s of generations, RESULTS 2r). docs/goal-cpu keeps the
    # distribution's mean, which flew better than the last generation's best agent; the
    # preset's champion file is the one of the two its validation flights pick.
    "goal_cpu": dict(GOAL, generations=490, validation_flights=1000),
    # The goal box on one GPU: docs/champion-3substeps's recipe (GOAL at the gpu preset's 512
    # agents), 240 generations: 936 s of generations in one piece on one H100 (seed 1, whose
    # champion learned the goal box but not the target wall: RESULTS 2s).
    # docs/champion-3substeps is the distribution's mean (then chosen by hand, scripts/
    # champion.py --genome mean), which flew better on validation flights than the best agent;
    # the preset's validation flights now make that choice. docs/champion went on from it at 6
    # substeps (--start-from, docs/champion/README.md).
    "goal_gpu": dict(GOAL, population=512, parents=32, checkpoint_every=10, generations=240,
                     validation_flights=1000),
    # The two stages on a small CPU: 390 + 100 generations, the 30 minutes of a 2-core machine
    # (docs/goal-strict-cpu: 1,670 s of generations, 1.1 % target wall, 58.0 % goal box).
    "goal_strict_cpu": dict(GOAL_STRICT, schedule=(390, 100), generations=490),
    # The two stages on one GPU: 150 + 40 generations of 512 agents, inside 15 minutes on one
    # H100 (docs/goal-strict-gpu, seed 2: 741 s of generations, 0.8 % target wall, 56.9 % goal
    # box).
    "goal_strict_gpu": dict(GOAL_STRICT, population=512, parents=32, checkpoint_every=10,
                            schedule=(150, 40), generations=190),
    # The original pymunk program's rules as read in its code (../shared/reference), at the
    # paper's size, with its GA and its scores all at once (one table, 'all'). Its arrow alone,
    # from a cannon fixed at pixel (300, 325) firing right; whole-degree elevations with no
    # aiming filter; a hit is a velocity change over 0.25 m/s (its impulse 300 on mass 12),
    # counted at every control step (its physics step: 1/120 s); the safe wall and the cannon
    # score without ending the flight, a hit on a goal box side scores +300 and ends it; no
    # flight time-out; its drag and spin halving; the network's outputs as world-angle targets
    # at up to 1.2 rad/s; single-point crossover, swap mutation nudging the swapped genes by
    # [0, gamma), genes clipped to [-1, 1]. What differs from it: docs/scene.md, "--preset original".
    "original": dict(population=16, parents=6, generations=700, episode_steps=7200,
                     episodes_per_agent=1, curriculum="single", single_table="all",
                     observation="paper", shapes=("arrow",), cannon_side="left",
                     cannon_height=(rules.original_pixel(300, 325)[1],) * 2,
                     aim_at_target=False, whole_degrees=True, contact_dv=rules.impulse_dv(),
                     count_per_step=True, continuing=("safe_wall", "cannon"), goal="sides",
                     flight_timeout=0.0, drag=0.02, spin_kept=0.5, command="world_angle",
                     crossover="single_point", mutation="swap_up", normalisation="clip"),
}


@functools.cache
def preset_config(name: str) -> RunConfig:
    """A preset's RunConfig (made once)."""
    return RunConfig.of(**PRESETS[name])


# Settings that fix the model, the rules and the policy network: agents that differ in none of
# them can fly in one batch (a sweep's champions on held-out flights).
MODEL_SETTINGS = tuple(n for n in NAMES if n.partition(".")[0] in ("physics", "rules", "policy"))
# Settings that fix what a genome means, the network and its inputs: a run may start from
# another run's genome (start_from) where they agree; its physics, its other rules, its
# episodes and its strategy may differ.
NETWORK_SETTINGS = (*(n for n in NAMES if n.partition(".")[0] == "policy"), "rules.observation",
                    "rules.frame", "rules.obs_scaling")
# And runs stepped together (a sweep) must share the backend and the shape of the batched call too.
SHARED_SETTINGS = ("backend", "threads", *MODEL_SETTINGS, "episode_steps", "episodes_per_agent")


def first_difference(configs, settings=SHARED_SETTINGS):
    """(setting, one value, another) of the first of `settings` the RunConfigs disagree on,
    or None."""
    first = configs[0]
    for c in configs[1:]:
        for name in settings:
            if c.get(name) != first.get(name):
                return name, first.get(name), c.get(name)
    return None
