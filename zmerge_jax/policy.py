"""Policy I/O: save and load a trained policy with its observation layout, and act with it greedily.

This is what every user of a trained policy needs (``zmerge eval``, the SUMO twin, studies), without the
trainer: the networks (``networks``), the greedy P-DQN action, the packing of the agents' rows and the
``policy.msgpack`` file. The trainer (``zmerge_jax.training``) builds on it; its ``checkpoint`` module adds
the whole training state for ``--resume``.

A policy file is one msgpack map ``{"meta", "state"}`` written to a temporary file in the same folder and
renamed over the old one, so an interrupted write never leaves a half-written file. ``meta`` holds the
format version, the method, the observation layout and the whole configuration; loading checks them and
says what does not match. ``load_policy`` also reads the networks out of a trainer's ``checkpoint.msgpack``.

A trainer's run folder holds both files as a pair: both carry the same ``pair`` token (the step and a random
id) in ``meta``, and ``checkpoint.msgpack`` is written first. A run stopped between the two writes leaves a
newer checkpoint beside an older policy; ``policy_file`` then reads the policy from the checkpoint (which
holds the networks too), so a run folder always yields the networks of its checkpoint.

    cfg, policy = load_policy("runs/NAME")   # policy(key, obs, state, params) -> HybridAction
"""
from __future__ import annotations

import json
import os
import tempfile
import time
import uuid
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
from flax import serialization

from zmerge_jax.actions import ObsGeometry, feasible_kinds
from zmerge_jax.config import Config, ConfigError, from_dict, to_dict
from zmerge_jax.methods import KEEP, NUM_ACTIONS, method_spec
from zmerge_jax.networks import NUM_PARAMS, ParamActor, QNetwork, make_action
from zmerge_jax.v2x import OBS_DIM

FORMAT = "zmerge-checkpoint"
VERSION = 1
OBS_LAYOUT = f"v2x-rsu8-ego4-nbr6x5-{OBS_DIM}"  # v2x.observe; change when the observation changes
CHECKPOINT_FILE = "checkpoint.msgpack"  # the trainer's whole state (zmerge_jax.training.checkpoint)
POLICY_FILE = "policy.msgpack"
BEST_POLICY_FILE = "best_policy.msgpack"   # the networks at the best in-training evaluation (training.loop)
NEG_INF = -1e9  # the Q-value of a discrete action the method does not allow


class CheckpointError(Exception):
    """A policy or checkpoint file that cannot be used: missing, corrupt, or made for something else."""


# -- the networks and the greedy action ------------------------------------------------------------
def networks(cfg: Config) -> tuple[ParamActor, QNetwork, tuple]:
    """(parameter actor, Q-network, (5,) bools of the method's allowed discrete actions) of ``cfg``."""
    spec, a = method_spec(cfg.env.method), cfg.agent
    mask = tuple(bool(k in spec.actions) for k in range(NUM_ACTIONS))
    return ParamActor(tuple(a.hidden)), QNetwork(tuple(a.hidden), a.multi_pass), mask


def feasibility(cfg: Config) -> ObsGeometry | None:
    """What masks the profiler's refusals (``agent.mask_infeasible``; ``actions.feasible_kinds``), or None."""
    return ObsGeometry.from_config(cfg) if cfg.agent.mask_infeasible else None


def allowed_kinds(mask, obs, geo: ObsGeometry | None):
    """(..., 5) bool: the method's ``mask`` and, with ``geo``, the kinds the profiler would carry out for ``obs``."""
    allowed = jnp.asarray(mask)
    return allowed if geo is None else allowed & feasible_kinds(obs, geo)


def init_networks(actor_net: ParamActor, q_net: QNetwork, obs_dim: int, key) -> tuple[dict, dict]:
    """Fresh (actor, Q) parameters for ``obs_dim`` observations."""
    ka, kq = jax.random.split(key)
    obs = jnp.zeros((1, obs_dim), jnp.float32)
    return actor_net.init(ka, obs), q_net.init(kq, obs, jnp.zeros((1, NUM_PARAMS), jnp.float32))


def greedy(actor_net: ParamActor, q_net: QNetwork, mask, actor, q, obs, geo: ObsGeometry | None = None):
    """(kind, x, masked Q-values) of the greedy P-DQN policy for a batch of observations (..., D):
    x = mu(s), k = argmax over the allowed k of Q(s, x)_k (``allowed_kinds``: with ``geo``, also feasible)."""
    x = actor_net.apply(actor, obs)
    qv = jnp.where(allowed_kinds(mask, obs, geo), q_net.apply(q, obs, x), NEG_INF)
    return jnp.argmax(qv, axis=-1).astype(jnp.int32), x, qv


def pack_agents(agents, capacity: int):
    """Flat indices of the first ``capacity`` True entries of ``agents`` (any shape) and their validity."""
    flat = agents.reshape(-1)
    (idx,) = jnp.nonzero(flat, size=capacity, fill_value=flat.shape[0])
    return idx, idx < flat.shape[0]


def act_packed(agent_fn, obs, agents, capacity: int, limits):
    """Run ``agent_fn(obs_rows) -> (kind, x)`` on the packed agents; every other slot keeps.

    Returns (HybridAction of agents' shape, (row of each packed entry, valid, obs_rows, kind_rows, x_rows)).
    """
    n_flat = agents.size
    idx, valid = pack_agents(agents, capacity)
    rows = jnp.minimum(idx, n_flat - 1)
    obs_rows = obs.reshape(n_flat, obs.shape[-1])[rows]
    kind_rows, x_rows = agent_fn(obs_rows)
    kind = jnp.full((n_flat,), KEEP, jnp.int32).at[idx].set(kind_rows, mode="drop")
    x = jnp.zeros((n_flat, NUM_PARAMS), jnp.float32).at[idx].set(x_rows, mode="drop")
    action = make_action(kind.reshape(agents.shape), x.reshape(agents.shape + (NUM_PARAMS,)), limits)
    return action, (rows, valid, obs_rows, kind_rows, x_rows)


def greedy_policy(actor_net: ParamActor, q_net: QNetwork, mask, actor, q, limits, capacity: int,
                  geo: ObsGeometry | None = None):
    """``policy(key, obs, state, params) -> HybridAction``: the greedy P-DQN action for the environment's agents
    (packed into ``capacity`` rows), keep for every other slot; ``geo``: ``greedy``'s."""
    def policy(key, obs, state, params):
        def act(obs_rows):
            kind, x, _ = greedy(actor_net, q_net, mask, actor, q, obs_rows, geo)
            return kind, x
        return act_packed(act, obs, state.agents, min(capacity, obs.shape[0]), limits)[0]
    return policy


# -- files -----------------------------------------------------------------------------------------
def new_pair(step: int) -> str:
    """A fresh ``pair`` token for the files of one save (module docstring)."""
    return f"{int(step)}-{uuid.uuid4().hex}"


def file_meta(cfg: Config, kind: str, step: int, pair: str | None = None) -> dict:
    """The ``meta`` of a policy (``kind="policy"``) or checkpoint (``"train_state"``) file."""
    return dict(format=FORMAT, version=VERSION, kind=kind, method=cfg.env.method, obs_layout=OBS_LAYOUT,
                obs_dim=OBS_DIM, step=int(step), saved_unix=time.time(), config=to_dict(cfg), pair=pair)


def encode(meta: dict, state) -> bytes:
    """One file's bytes: msgpack of ``{"meta": JSON of meta, "state": flax state dict of state}``."""
    return serialization.msgpack_serialize({"meta": json.dumps(meta), "state": serialization.to_state_dict(state)})


def write_atomic(path: Path, payload: bytes) -> None:
    """``payload`` into ``path`` through a temporary file in the same folder, flushed, then renamed."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(payload)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def read_file(path: Path) -> tuple[dict, dict]:
    """(meta, state dict) of a policy or checkpoint file, checked for format, version and observation layout."""
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        meta = json.loads(raw["meta"])
        state = raw["state"]
    except Exception as err:  # msgpack, JSON or a missing key: the file is not a readable checkpoint
        raise CheckpointError(f"{path} is not a readable zmerge checkpoint (corrupt or truncated?): {err}") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a zmerge checkpoint (format {meta.get('format')!r})")
    if meta.get("version") != VERSION:
        raise CheckpointError(f"{path} has checkpoint version {meta.get('version')}; this zmerge reads {VERSION}")
    if meta.get("obs_layout") != OBS_LAYOUT or meta.get("obs_dim") != OBS_DIM:
        raise CheckpointError(f"{path} was trained on observation layout {meta.get('obs_layout')!r} "
                              f"({meta.get('obs_dim')} numbers); this zmerge observes {OBS_LAYOUT!r} ({OBS_DIM})")
    return meta, state


def read_config(meta: dict, path: Path) -> Config:
    try:
        return from_dict(Config, meta["config"])
    except (ConfigError, KeyError) as err:
        raise CheckpointError(f"{path}: its configuration does not load in this zmerge: {err}") from None


def check_method(meta: dict, method: str | None, path: Path) -> None:
    if method is not None and meta.get("method") != method:
        raise CheckpointError(f"{path} holds a {meta.get('method')!r} policy, not {method!r}")


def save_policy(run_dir: str | Path, cfg: Config, actor, q, step: int, pair: str | None = None,
                name: str = POLICY_FILE) -> Path:
    """Write ``name`` (default ``policy.msgpack``: the networks ``actor`` and ``q`` trained on ``cfg``) into
    ``run_dir``; ``pair``: the token of the checkpoint it belongs to, if any (module docstring)."""
    path = Path(run_dir) / name
    write_atomic(path, encode(file_meta(cfg, "policy", step, pair), {"actor": actor, "q": q}))
    return path


def pair_of(path: Path) -> str | None:
    """The ``pair`` token of a policy or checkpoint file, read from its meta alone (None if unreadable or
    absent): the meta is the map's first entry, so the state (the buffer, in a checkpoint) is not decoded."""
    import msgpack
    try:
        with path.open("rb") as f:
            unpacker = msgpack.Unpacker(f, raw=False)
            for _ in range(unpacker.read_map_header()):
                if unpacker.unpack() == "meta":
                    return json.loads(unpacker.unpack()).get("pair")
                unpacker.skip()
    except Exception:
        return None
    return None


def policy_file(run_dir: str | Path) -> Path:
    """The file a run folder's policy is read from: ``policy.msgpack`` when it belongs to the folder's
    checkpoint (the same ``pair`` token) or there is no checkpoint, else ``checkpoint.msgpack`` (module
    docstring), with a warning."""
    run_dir = Path(run_dir)
    policy, full = run_dir / POLICY_FILE, run_dir / CHECKPOINT_FILE
    if not policy.is_file():
        return full
    if not full.is_file() or pair_of(policy) == pair_of(full):
        return policy
    warnings.warn(f"{policy} does not belong to {full} (a save was stopped between the two files): reading the "
                  f"policy from the checkpoint", RuntimeWarning, stacklevel=2)
    return full


def load_policy(path: str | Path, method: str | None = None, capacity: int | None = None):
    """(Config, Policy) of a run folder or a ``policy.msgpack``/``checkpoint.msgpack`` file.

    The policy is ``policy(key, obs, state, params) -> HybridAction`` for one environment (the interface of
    ``zmerge_jax.agents.reference``), greedy over the method's allowed actions, acting for up to
    ``capacity`` agents (default: every vehicle slot). ``method``, when given, must be the file's method.
    """
    from zmerge_jax.env import MergeEnv

    path = Path(path)
    if path.is_dir():
        path = policy_file(path)
    meta, state = read_file(path)
    check_method(meta, method, path)
    cfg = read_config(meta, path)
    nets = state["learner"] if meta.get("kind") == "train_state" else state
    actor_net, q_net, mask = networks(cfg)
    template_actor, template_q = init_networks(actor_net, q_net, OBS_DIM, jax.random.PRNGKey(0))
    try:
        actor = serialization.from_state_dict(template_actor, nets["actor"])
        q = serialization.from_state_dict(template_q, nets["q"])
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: the networks do not match its configuration: {err}") from None
    env, _ = MergeEnv.from_config(cfg)
    return cfg, greedy_policy(actor_net, q_net, mask, actor, q, env.limits, capacity or env.num_agents,
                              feasibility(cfg))
