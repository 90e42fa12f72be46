"""Policies: what turns an observation into the arm's joint-rate commands.

Every policy is a `Policy`: `prepare(params)` once per agent and episode, `apply(prepared,
obs)` at every control step (the backends call both; `policy(params, obs)` does both at once).

- `Network`: the controller, a feedforward network 28 -> 100 -> 3 with one flat genome per
  agent (28 inputs with the paper's observation, 32 with "sincos"; `inputs` follows the rules'
  observation). The paper's network is linear on both layers with no biases: 28*100 + 100*3 =
  3,100 genes, initialised uniform in [-1, 1]. Its three outputs are joint rates: scaled by
  `output_scale` (the original's earlier version used 2.5 to 4) and clipped to the actuators'
  range. Or, with command="world_angle" (the original program's last version), each output
  is a link's target world angle, which a proportional controller turns into a joint rate of
  at most 1.2 rad/s. With `base="interceptor"` it is a residual policy: its output adds to
  the Interceptor's.
- `Still`: the arm held still (a baseline).
- `Interceptor`: a scripted baseline that reads the "intercept" inputs.
- `Program`: a scripted open-loop motion timed from each launch (what the arm can reach).
- `Mixed`: a network, a still arm or a scripted policy per agent, so that a champion and the
  baselines fly in one batch (held-out evaluation).

A second kind of network, `network="brax_ppo"`, is the policy PPO trains through Brax
(scripts/ppo.py): Brax's MLP policy network in its deterministic mode, flattened into a genome
like any other so that evaluate.py, render.py and results.py replay it unchanged. See
`PolicyConfig.network`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from shaper import observation as observation_lib, rules
from shaper.usage import Range, check_settings, setting

BASES = ("none", "interceptor")
# What the network's outputs command: "rate", each joint's rate (the paper's); "world_angle",
# each link's world angle, reached by a proportional controller (the original program's).
COMMANDS = ("rate", "world_angle")
ACTIVATIONS = {
    "linear": lambda x: x,
    "tanh": jnp.tanh,
    "relu": jax.nn.relu,
    "swish": jax.nn.swish,      # Brax's default (flax.linen.swish is jax.nn.swish)
}
# "paper": the evolved network (every layer activated, output x output_scale, clipped).
# "brax_ppo": Brax's PPO policy (brax.training.agents.ppo.networks, tanh_normal), deterministic:
#   obs normalised by the running mean and std PPO kept, hidden layers activated, a linear
#   last layer of 2 x 3 outputs (the action distribution's loc, then its scale), the action
#   tanh(loc) in [-1, 1], the command action x max_rate (as shaper.env.ShaperEnv.command).
#   Genome: mean (inputs,), std (inputs,), then each layer's W (in, out) and b (out,).
NETWORKS = ("paper", "brax_ppo")
# The default network reads the default observation (a run's follows its own, RunConfig).
N_INPUTS = len(rules.OBSERVATIONS[rules.RulesConfig.observation])
N_OUTPUTS = 3


@dataclasses.dataclass(frozen=True)
class PolicySettings:
    """The policy stage's settings, as a run declares them (RunConfig.policy), each declared
    once (usage.setting) and checked here. A PolicyConfig adds what follows from the other
    stages (the inputs, the rate limit)."""

    hidden: tuple = setting((100,), Range(1, 4096, integer=True, note="units of each hidden layer"),
                            "hidden layer sizes, e.g. 100 or 64/64")
    activation: str = setting("linear", choices=tuple(ACTIVATIONS),
                              help="hidden-layer activation: linear (the paper's), tanh, relu or swish")
    biases: bool = setting(False, help="the network's layers have biases")
    # "none": the network alone (the paper's). "interceptor": the network's output is added to
    # the scripted Interceptor's command (a residual policy), which reads its inputs under
    # `base_rules` (a rules.RulesConfig with the "intercept" observation).
    base: str = setting("none", choices=BASES,
                        help="none (the network alone) or interceptor (the network's output "
                             "adds to the scripted interceptor's: a residual policy)")
    output_scale: float = setting(0.0, Range(0, 100, unit="rad/s", note="0: the joint-rate limit"),
                                  "rad/s per unit of network output (0: the joint-rate limit)")
    # command="world_angle", the original program's controller: output x angle_scale, clipped
    # to +-10 and then to +-pi, is link i's target world angle (pymunk's, clockwise on screen:
    # ours is its negative), and joint i's rate is angle_gain x (target - the link's world
    # angle), clipped to +-angle_rate. The world angles are read from the inputs under
    # `command_rules` (observation.input_world_angles), the rules config of the observation.
    command: str = setting("rate", choices=COMMANDS,
                           help="rate (outputs are joint rates) or world_angle (the original's "
                                "controller: outputs are links' target world angles)")
    network: str = setting("paper", choices=NETWORKS,
                           help="paper (the evolved MLP) or brax_ppo (Brax's, for PPO)")

    def __post_init__(self):
        check_settings(self)
        if self.network == "brax_ppo" and not (self.biases and self.base == "none"
                                               and self.command == "rate"):
            raise ValueError("network='brax_ppo' is Brax's MLP: it has biases, no base policy "
                             "and commands joint rates (command='rate')")
        if self.command == "world_angle" and self.base != "none":
            raise ValueError(f"command='world_angle' with base={self.base!r}: the world-angle "
                             "controller drives the network's output alone (base='none')")


@dataclasses.dataclass(frozen=True)
class PolicyConfig(PolicySettings):
    """A policy's settings and what they take from the other stages: the joint-rate limit, the
    inputs, and the rules the base policy and the world-angle controller read."""

    max_rate: float = setting(4.0, Range(0, 100, open_low=True, unit="rad/s"),
                              "rad/s: the scene's control range")
    inputs: int = setting(N_INPUTS, Range(1, 10_000, integer=True), "the network's inputs")
    base_rules: object = None
    angle_scale: float = 1.1
    angle_gain: float = 1.9 - 0.5 + 0.0005     # 1/s, as the original wrote it
    angle_rate: float = 1.2                    # rad/s
    command_rules: object = None

    def __post_init__(self):
        super().__post_init__()
        if int(self.inputs) < 1:
            raise ValueError(f"inputs={self.inputs!r}: the network needs >= 1 input")
        if self.base == "interceptor":
            Interceptor(self.base_rules, max_rate=self.max_rate)   # names what it lacks
        if self.command == "world_angle":
            if not isinstance(self.command_rules, rules.RulesConfig):
                raise ValueError("command='world_angle' reads the links' angles from the inputs: "
                                 "give command_rules, the observation's rules.RulesConfig")
            if not (self.angle_gain > 0 and self.angle_rate > 0 and self.angle_scale > 0):
                raise ValueError(f"angle_gain={self.angle_gain!r}, angle_rate={self.angle_rate!r}, "
                                 f"angle_scale={self.angle_scale!r}: must be > 0")

    @classmethod
    def of(cls, settings: PolicySettings, rules_config, max_rate: float) -> "PolicyConfig":
        """A run's policy: its settings, the inputs of its rules' observation, the scene's
        joint-rate limit, and its rules for the base policy and the world-angle controller."""
        return cls(**{f.name: getattr(settings, f.name) for f in dataclasses.fields(PolicySettings)},
                   max_rate=max_rate, inputs=len(rules.observation_names(rules_config)),
                   base_rules=rules_config if settings.base != "none" else None,
                   command_rules=rules_config if settings.command != "rate" else None)

    @property
    def rate_scale(self) -> float:
        """rad/s per unit of network output: output_scale, or the rate limit where it is 0."""
        return self.output_scale or self.max_rate

    @property
    def layer_sizes(self):
        outputs = 2 * N_OUTPUTS if self.network == "brax_ppo" else N_OUTPUTS
        return (int(self.inputs), *map(int, self.hidden), outputs)

    @property
    def normalizer_genes(self) -> int:
        """Genes ahead of the layers: the observation's mean and std (brax_ppo), else none."""
        return 2 * int(self.inputs) if self.network == "brax_ppo" else 0

    @property
    def n_genes(self) -> int:
        sizes = self.layer_sizes
        return self.normalizer_genes + sum(a * b + (b if self.biases else 0)
                                           for a, b in zip(sizes[:-1], sizes[1:]))


def unflatten(config: PolicyConfig, genome):
    """Split a genome (G,) into [(W (in, out), b (out,) or None), ...] layer by layer (after
    the normalizer's genes, see `normalizer`)."""
    layers, at = [], config.normalizer_genes
    sizes = config.layer_sizes
    for a, b in zip(sizes[:-1], sizes[1:]):
        w = genome[at: at + a * b].reshape(a, b)
        at += a * b
        bias = None
        if config.biases:
            bias = genome[at: at + b]
            at += b
        layers.append((w, bias))
    return layers


def normalizer(config: PolicyConfig, genome):
    """(mean (inputs,), std (inputs,)) of a brax_ppo genome's observation normalizer."""
    n = int(config.inputs)
    return genome[:n], genome[n:2 * n]


def flatten(config: PolicyConfig, layers, mean=None, std=None) -> np.ndarray:
    """The genome (G,) float32 of `layers` [(W (in, out), b (out,) or None), ...] and, for
    brax_ppo, the normalizer's mean and std (inputs,): the inverse of unflatten."""
    parts = [] if config.network != "brax_ppo" else [np.asarray(mean), np.asarray(std)]
    for w, b in layers:
        parts += [np.asarray(w).reshape(-1)] + ([] if b is None else [np.asarray(b)])
    genome = np.concatenate(parts).astype(np.float32)
    if genome.shape != (config.n_genes,):
        raise ValueError(f"{genome.shape[0]} genes for a network of {config.n_genes} "
                         f"(layers {config.layer_sizes})")
    return genome


class Policy:
    """What a backend flies for one agent. `prepare(params)` turns the agent's parameters
    into what `apply(prepared, obs)` reads at every control step (obs: (inputs,) ->
    joint-rate commands (3,) in the control range); backends prepare every agent once per
    call, not every step. Policies are frozen dataclasses: hashable, so a jitted episode takes
    one as a static argument."""

    def prepare(self, params):
        """What `apply` reads (default: the parameters as given)."""
        return params

    def apply(self, prepared, obs):
        raise NotImplementedError

    def __call__(self, params, obs):
        return self.apply(self.prepare(params), obs)


@dataclasses.dataclass(frozen=True)
class Still(Policy):
    """A still arm: commands zero joint rates, whatever its parameters."""

    def apply(self, prepared, obs):
        del prepared
        return jnp.zeros(N_OUTPUTS, obs.dtype)


@dataclasses.dataclass(frozen=True)
class Network(Policy):
    """The evolved network: params are one genome (G,).

    `prepare` unflattens it once per episode. A linear network without biases (the paper's)
    is one matrix, W1 @ W2 @ ...: `prepare` multiplies it out, and each step costs one
    (inputs x 3) product instead of one per layer."""

    config: PolicyConfig

    def prepare(self, genome):
        layers = unflatten(self.config, genome)
        if self.config.network == "brax_ppo":
            return {"normalizer": normalizer(self.config, genome), "layers": layers}
        if self.config.activation == "linear" and not self.config.biases:
            return [(functools.reduce(jnp.matmul, [w for w, _ in layers]), None)]
        return layers

    def apply(self, layers, obs):
        act = ACTIVATIONS[self.config.activation]
        if self.config.network == "brax_ppo":
            return self._apply_brax(layers, obs, act)
        x = obs
        for w, b in layers:
            x = act(x @ w + (0.0 if b is None else b))
        if self.config.command == "world_angle":
            return world_angle_rates(self.config, x, obs)
        out = x * self.config.rate_scale
        if self.config.base == "interceptor":
            out = out + Interceptor(self.config.base_rules, max_rate=self.config.max_rate)(None, obs)
        return jnp.clip(out, -self.config.max_rate, self.config.max_rate)

    def _apply_brax(self, prepared, obs, act):
        """Brax's PPO policy in deterministic mode (NormalTanhDistribution.mode: tanh(loc))."""
        mean, std = prepared["normalizer"]
        x = (obs - mean) / std
        *hidden, (w_out, b_out) = prepared["layers"]
        for w, b in hidden:
            x = act(x @ w + b)
        loc = (x @ w_out + b_out)[:N_OUTPUTS]
        return jnp.tanh(loc) * self.config.max_rate


def world_angle_rates(config: PolicyConfig, out, obs):
    """The original program's controller: joint rates (3,) from the network's outputs `out`
    (3,), read as the links' target world angles, and the inputs `obs` (the links' world
    angles now, observation.input_world_angles under config.command_rules). See PolicyConfig."""
    target = -jnp.clip(jnp.clip(out * config.angle_scale, -10.0, 10.0), -jnp.pi, jnp.pi)
    names = rules.observation_names(config.command_rules)
    angle = observation_lib.input_world_angles(config.command_rules, lambda n: obs[names.index(n)])
    rate = jnp.clip(config.angle_gain * (target - angle), -config.angle_rate, config.angle_rate)
    return jnp.clip(rate, -config.max_rate, config.max_rate).astype(obs.dtype)


def make_policy(config: PolicyConfig) -> Network:
    """The network of `config`: policy(genome, obs) -> joint-rate commands in the control range."""
    return Network(config)


def uniform_genomes(key, size: int, n_genes: int):
    """(size, n_genes) float32 genomes, uniform in [-1, 1] as the original program drew them."""
    return jax.random.uniform(key, (size, n_genes), jnp.float32, -1.0, 1.0)


def init_population(config: PolicyConfig, key, size: int):
    """(size, G) genomes for this network, uniform in [-1, 1] (a brax_ppo normalizer: mean 0,
    std 1, as PPO starts it)."""
    genomes = uniform_genomes(key, size, config.n_genes)
    if config.network == "brax_ppo":
        n = int(config.inputs)
        genomes = genomes.at[:, :n].set(0.0).at[:, n:2 * n].set(1.0)
    return genomes


def interceptor_can_read(rules_config) -> bool:
    """Whether observations under `rules_config` carry what the Interceptor reads."""
    return (isinstance(rules_config, rules.RulesConfig)
            and "crossing_z" in rules.observation_names(rules_config))


@dataclasses.dataclass(frozen=True)
class Interceptor(Policy):
    """A scripted baseline, not evolved: what the arm does with the "intercept" inputs and a
    simple rule. The straight arm stands in the way: straight up while the flight will cross
    the vertical line through the base above it (`observation.crossing`), straight down while it
    will cross below; it turns between the two through the side away from the incoming flight
    (the target wall's side). The elbow and wrist are held straight. Each joint's command is
    gain x angle error, clipped to the joint-rate limit. `params` is ignored.

    Two variants did clearly worse in exploratory runs that were not kept (on an earlier
    version of this class): turning through the flight's own side, where the rising arm meets
    the polygon mid-swing and bats it on; and turning the arm towards where the flight comes
    within reach, where a link that tracks the polygon sweeps along with it."""

    rules_config: rules.RulesConfig
    gain: float = 8.0             # rad/s per rad of error
    max_rate: float = 4.0

    def __post_init__(self):
        if not interceptor_can_read(self.rules_config):
            observation = getattr(self.rules_config, "observation", None)
            raise ValueError(f"observation={observation!r}: the interceptor needs the "
                             "'intercept' observation")

    def apply(self, prepared, obs):
        del prepared
        names = rules.observation_names(self.rules_config)
        at = lambda name: obs[names.index(name)]
        world = observation_lib.input_link_angles(self.rules_config, at)
        wrap = lambda a: jnp.angle(jnp.exp(1j * a))
        # Angles 0 (down) and +-pi (up) meet on the far side: +pi/2 points right, and a flight
        # from the left (vx > 0) is met by turning through the right half, and vice versa.
        away = jnp.where(at("polygon_vx") >= 0, 1.0, -1.0)
        centre = away * jnp.pi / 2
        shoulder = centre + wrap(world[0] - centre)       # continuous through the far side
        # crossing_z is the height now when nothing approaches: the arm waits on that side.
        target = jnp.where(at("crossing_z") > 0, away * jnp.pi, 0.0)
        error = jnp.stack([target - shoulder, -wrap(world[1] - world[0]),
                           -wrap(world[2] - world[1])])
        return jnp.clip(self.gain * error, -self.max_rate, self.max_rate).astype(obs.dtype)


@dataclasses.dataclass(frozen=True)
class Program(Policy):
    """A scripted open-loop motion, not evolved: the same joint rates for every flight, timed
    from its launch. params {"rates": (segments, 3)} in [-1, 1]: segment i's joint rates over
    max_rate, flown from i x segment_seconds to (i + 1) x segment_seconds of the flight's age;
    after the last segment the arm holds still. In the cannon's frame (rules frame="cannon")
    one program serves both sides. It reads only the "flight_age" input, so that many programs
    can be flown on the same flights (scripts/reach.py: which outcomes the arm can reach at
    all)."""

    rules_config: rules.RulesConfig
    segment_seconds: float = 0.25
    max_rate: float = 4.0

    def __post_init__(self):
        names = rules.observation_names(self.rules_config) if isinstance(
            self.rules_config, rules.RulesConfig) else ()
        if "flight_age" not in names:
            observation = getattr(self.rules_config, "observation", None)
            raise ValueError(f"observation={observation!r}: a program needs the 'flight_age' "
                             "input of the 'intercept' observations")
        if not self.segment_seconds > 0:
            raise ValueError(f"segment_seconds={self.segment_seconds!r}: must be > 0")

    def apply(self, prepared, obs):
        rates = prepared["rates"]
        names = rules.observation_names(self.rules_config)
        age = observation_lib.input_flight_age(self.rules_config, lambda name: obs[names.index(name)])
        segment = jnp.floor(age / self.segment_seconds).astype(jnp.int32)
        inside = segment < rates.shape[0]
        ctrl = rates[jnp.clip(segment, 0, rates.shape[0] - 1)] * self.max_rate
        return jnp.where(inside, jnp.clip(ctrl, -self.max_rate, self.max_rate), 0.0).astype(obs.dtype)


@dataclasses.dataclass(frozen=True)
class Mixed(Policy):
    """Per agent, the network, a still arm or a scripted policy: params {"genome": (G,),
    "still": bool, "scripted": bool}. One policy lets a champion and its baselines share one
    batch and one compile."""

    net: Network
    scripted: Policy

    def prepare(self, params):
        return dict(params, genome=self.net.prepare(params["genome"]))

    def apply(self, prepared, obs):
        ctrl = jnp.where(prepared["scripted"], self.scripted(None, obs),
                         self.net.apply(prepared["genome"], obs))
        return jnp.where(prepared["still"], Still()(None, obs), ctrl)
