"""Checkpoints, champions and genomes: saved atomically beside the .json that says what each is
and replays it, and loaded back (load_champion needs no trainer).

  <name>.npz    the arrays: a trainer's whole state and its generation's best agents, or one genome
  <name>.json   what it is (generation, milestone, engine: sim.engine), written last, naming its
                .npz; a genome's also the RunConfig that replays it
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from shaper import policy as policy_lib
from shaper import sim
from shaper.files import atomic_write, npz_bytes, read_config, read_json, read_npz
from shaper.metrics import read_metrics
from shaper.settings import (GENOMES, NETWORK_SETTINGS, RunConfig, UsageError, first_difference,
                             short_name)


def _flatten(tree):
    """A pytree -> {path: numpy array}, PRNG keys as their key data."""
    out = {}
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = jax.tree_util.keystr(path)
        if jnp.issubdtype(getattr(leaf, "dtype", np.float32), jax.dtypes.prng_key):
            out["key:" + name] = np.asarray(jax.random.key_data(leaf))
        else:
            out[name] = np.asarray(leaf)
    return out


def _unflatten(template, arrays):
    """Inverse of _flatten into the structure of `template`."""
    leaves, treedef = jax.tree_util.tree_flatten_with_path(template)
    values = []
    for path, leaf in leaves:
        name = jax.tree_util.keystr(path)
        if "key:" + name in arrays:
            data = jnp.asarray(arrays["key:" + name])
            if data.shape != jax.random.key_data(leaf).shape:
                raise UsageError(f"checkpoint key {name} has shape {data.shape}, "
                                 f"this run needs {jax.random.key_data(leaf).shape}")
            values.append(jax.random.wrap_key_data(data))
        elif name in arrays:
            value = jnp.asarray(arrays[name])
            if value.shape != np.shape(leaf):
                raise UsageError(f"checkpoint field {name} has shape {value.shape}, "
                                 f"this run needs {np.shape(leaf)}")
            values.append(value.astype(leaf.dtype))
        else:
            raise UsageError(f"checkpoint lacks field {name}")
    return jax.tree_util.tree_unflatten(treedef, values)


def check_genomes(path, genomes: np.ndarray, config) -> np.ndarray:
    """`genomes` ((G,) or (P, G)) as float32 if each is finite and has the genes of the network
    of `config` (a RunConfig); else a UsageError naming `path` and both sizes."""
    genomes = np.asarray(genomes, np.float32)
    need = config.policy_config().n_genes
    if genomes.ndim not in (1, 2) or genomes.shape[-1] != need:
        have = genomes.shape[-1] if genomes.ndim else 0
        raise UsageError(f"{str(path)!r} holds a genome of {have} genes, but its run's network "
                         f"(layers {config.policy_config().layer_sizes}) has {need}: it belongs "
                         "to another network")
    bad = int(np.size(genomes) - np.isfinite(genomes).sum())
    if bad:
        raise UsageError(f"{str(path)!r}: {bad} of its genome's {genomes.size} weights are not "
                         "finite (NaN or inf): a failed or damaged checkpoint")
    return genomes


CHECKPOINT_AGENTS = 16


def checkpoint_name(generation: int) -> str:
    """The numbered checkpoint of `generation` (checkpoints/<name>.{npz,json})."""
    return f"gen_{int(generation):05d}"


def save_checkpoint(path: pathlib.Path, trainer, state, info: dict, stats):
    """Write `path`.npz (every array of the state, and the generation's population and scores
    from `stats`, whatever the strategy keeps, so that any checkpoint names its best agent) and
    `path`.json (what it is), atomically: the .json is written last and names the .npz, so a
    reader never sees half a checkpoint."""
    arrays = {"state/" + k: v for k, v in _flatten(state).items()}
    # The generation's best agents, best first (all of them up to CHECKPOINT_AGENTS): enough to
    # name the champion and replay the best few, without the whole population in every file
    # (a GA's population is in its state, which resuming needs; an evolution strategy resumes
    # from its distribution alone).
    scores = champion_scores(stats)
    best = np.argsort(-scores, kind="stable")[:CHECKPOINT_AGENTS]
    arrays["population"] = np.asarray(stats["population"])[best]
    arrays["scores"] = scores[best]
    arrays["rng_key"] = np.asarray(jax.random.key_data(trainer.key))
    atomic_write(path.with_suffix(".npz"), npz_bytes(arrays))
    meta = {"generation": int(state.generation),
            "milestone": trainer.table_names[int(state.curriculum.milestone)],
            "npz": path.with_suffix(".npz").name, "engine": sim.engine(trainer.backend), **info}
    atomic_write(path.with_suffix(".json"), json.dumps(meta, indent=1).encode())


def champion_scores(stats) -> np.ndarray:
    """A generation's scores with failed episodes (non-finite) at -inf: the champion is their
    argmax, in the champion file and in any checkpoint alike."""
    return np.where(np.asarray(stats["finite"]), np.asarray(stats["fitness"]), -np.inf)


def load_checkpoint(path: pathlib.Path, template):
    """The state saved at `path`, in the structure (and shapes) of `template`, a fresh state
    of the run's trainer."""
    arrays = read_npz(path.with_suffix(".npz"))
    return _unflatten(template, {k[len("state/"):]: v for k, v in arrays.items()
                                 if k.startswith("state/")})


def save_genome(path: pathlib.Path, config: RunConfig, genome, **meta):
    """`path`.npz (one genome, (G,)) and `path`.json (`meta`, and the RunConfig `config` that
    replays it: load_champion reads it back), the .json last: any trainer's champion, or a
    checkpoint that holds one agent (a PPO run's)."""
    meta = {**meta, "run": config.to_json(), "n_genes": int(np.size(genome)),
            "npz": path.with_suffix(".npz").name}
    atomic_write(path.with_suffix(".npz"), npz_bytes({"genome": np.asarray(genome, np.float32)}))
    atomic_write(path.with_suffix(".json"), json.dumps(meta, indent=1).encode())


def save_champion(run_dir: pathlib.Path, trainer, genome, score: float, generation: int,
                  table: str):
    """champion.npz (the genome) and champion.json (everything that replays it). `score` is
    its mean episode score in the last generation, under `table`."""
    save_genome(run_dir / "champion", trainer.config, genome, score=float(score),
                generation=int(generation), table=table, engine=sim.engine(trainer.backend))


@dataclasses.dataclass(frozen=True)
class Champion:
    """A trained agent and the settings it was trained under."""

    genome: np.ndarray
    config: RunConfig
    score: float
    generation: int
    table: str          # the score table of its last generation
    path: pathlib.Path  # the .json it was loaded from (its .npz lies beside it)

    def policy(self):
        return policy_lib.make_policy(self.config.policy_config())


ES_MEAN = "state/.strategy.inner.mean"


def ranking(scores) -> np.ndarray:
    """The indices of a population's agents, best score first; NaN and inf scores rank last."""
    scores = np.asarray(scores, np.float64)
    return np.argsort(-np.where(np.isfinite(scores), scores, -np.inf), kind="stable")


def checkpoint_json(path) -> pathlib.Path:
    """The .json of a checkpoint given as a run directory (its champion), a champion or a
    checkpoint, with or without its suffix."""
    path = pathlib.Path(path)
    return (path / "champion.json" if path.is_dir() else path).with_suffix(".json")


def read_checkpoint(path) -> tuple:
    """(its .json, what it holds, its run directory) of a checkpoint (checkpoint_json), or a
    UsageError naming a path that does not exist."""
    path = checkpoint_json(path)
    if not path.exists():
        raise UsageError(f"checkpoint {str(path)!r} does not exist: give a run directory, its "
                         "champion.json or a checkpoint .json")
    run_dir = path.parent if path.name == "champion.json" else path.parent.parent
    meta = read_json(path, "checkpoint")
    if not isinstance(meta, dict):
        raise UsageError(f"checkpoint {str(path)!r} is damaged: not a checkpoint's description")
    return path, meta, run_dir


def _run_config(meta: dict, run_dir: pathlib.Path, path: pathlib.Path) -> RunConfig:
    """The RunConfig a checkpoint replays under: its own (UsageError naming `path`, its .json,
    where damaged), or its run directory's."""
    if "run" in meta:
        return read_config(path, meta["run"])
    return read_config(run_dir / "config.json")


def load_champion(path, genome: str = "best") -> Champion:
    """Load a champion from a run directory, its champion.{npz,json}, or any checkpoint
    (the best agent of that checkpoint's population; in an evosax strategy's checkpoint
    written before populations were saved, the distribution's mean).

    genome "mean": an evolution strategy's distribution mean instead, from the checkpoint (a
    run directory's or champion's: its latest)."""
    if genome not in GENOMES:
        raise UsageError(f"genome={genome!r}: choose one of {GENOMES}")
    path = checkpoint_json(path)
    if genome == "mean" and path.name == "champion.json":
        path = path.parent / "checkpoints" / "latest.json"
    path, meta, config, z = _open(path)
    npz = path.with_suffix(".npz")
    if genome == "mean":
        if ES_MEAN not in z:
            raise UsageError(f"{str(path)!r}: strategy {config.strategy.name!r} keeps no "
                             "distribution mean: use genome 'best'")
        genome = z[ES_MEAN]
    elif "genome" in z:
        genome = z["genome"]
    elif "population" in z and "scores" in z:
        genome = z["population"][ranking(z["scores"])[0]]
    elif ES_MEAN in z:   # an evosax run's checkpoint from before populations were saved
        genome = z[ES_MEAN]
    else:
        raise UsageError(f"{str(npz)!r} holds no genome or population")
    genome = check_genomes(npz, genome, config)
    if genome.ndim != 1:
        raise UsageError(f"{str(npz)!r} holds a {genome.shape} array where one genome belongs")
    return _champion(genome, config, meta, path)


def load_start(config: RunConfig) -> np.ndarray | None:
    """The genome (G,) a fresh run of `config` starts its search from: the `start_genome` of
    its `start_from` (load_champion), or None where it has none. UsageError naming the path
    where it does not load, holds no finite genome, or was trained with another network than
    this run's (settings.NETWORK_SETTINGS: the policy's settings and the observation)."""
    if config.start_from is None:
        return None
    flag = f"--start-from {config.start_from!r}"
    try:
        champion = load_champion(config.start_from, config.start_genome)
    except UsageError as e:
        raise UsageError(f"{flag}: {e}") from None
    differ = first_difference([champion.config, config], NETWORK_SETTINGS)
    if differ:
        name, have, want = differ
        raise UsageError(f"{flag}: its network has {short_name(name)}={have!r} but this run "
                         f"asks for {want!r}: a run starts from a genome of its own network "
                         "(physics, the other rules, episodes and the strategy may differ)")
    return check_genomes(champion.path.with_suffix(".npz"), champion.genome, config)


def load_best_agents(path, agents: int) -> tuple:
    """(the best agent as a Champion, the `agents` best genomes (n, G) best first, their indices
    in the population (n,), their scores (n,)) of a checkpoint that keeps its population, read
    once; only the chosen genomes are checked (NaN agents elsewhere do not matter)."""
    path, meta, config, z = _open(path)
    npz = path.with_suffix(".npz")
    if "population" not in z or "scores" not in z:
        raise UsageError(f"{str(path)!r} holds one agent: give a checkpoint with a population "
                         "(checkpoints/*.json)")
    order = ranking(z["scores"])[:agents]
    genomes = check_genomes(npz, z["population"][order], config)
    return _champion(genomes[0], config, meta, path), genomes, order, np.asarray(z["scores"])[order]


def _open(path) -> tuple:
    """(its .json, what it holds, the RunConfig that replays it, its npz arrays) of a checkpoint."""
    path, meta, run_dir = read_checkpoint(path)
    return path, meta, _run_config(meta, run_dir, path), read_npz(path.with_suffix(".npz"))


def _champion(genome, config, meta: dict, path) -> Champion:
    return Champion(genome=genome, config=config,
                    score=float(meta.get("score", math.nan)), generation=int(meta.get("generation", -1)),
                    table=meta.get("table") or meta.get("milestone") or "all", path=path)


def trained_so_far(path) -> dict:
    """How much training a checkpoint (or champion) at `path` had: {"steps": simulated control
    steps, "seconds": the run's wall clock to it}. A PPO checkpoint (shaper.ppo) keeps its
    steps (env_steps) and its metrics.csv the elapsed seconds of each evaluation; an evolution
    run's is its generation x population x episodes x episode steps (the run's config), its
    seconds the sum of the generations' wall_seconds (in a sweep, the whole sweep's)."""
    path, meta, run_dir = read_checkpoint(path)
    rows = read_metrics(run_dir / "metrics.csv")
    if "env_steps" in meta:
        done = [r for r in rows if int(r["env_steps"]) <= int(meta["env_steps"])]
        return {"steps": int(meta["env_steps"]),
                "seconds": float(done[-1]["elapsed_seconds"]) if done else math.nan}
    generation = int(meta["generation"])
    done = [float(r["wall_seconds"]) for r in rows if int(r["generation"]) <= generation]
    return {"steps": generation * _run_config(meta, run_dir, path).steps_per_generation,
            "seconds": sum(done) if len(done) == generation else math.nan}
