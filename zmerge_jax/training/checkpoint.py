"""Checkpoints: the whole training state for ``--resume``, and the policy alone for evaluation.

A run folder holds ``checkpoint.msgpack`` (everything: networks, optimisers, buffer, environments, PRNG key,
step) and ``policy.msgpack`` (the networks only). Each file is one msgpack map ``{"meta", "state"}``
written to a temporary file in the same folder and renamed over the old one, so an interrupted write
never leaves a half-written checkpoint. ``meta`` holds the format version, the method, the observation
layout and the whole configuration; loading checks them and says what does not match.

The two files are a pair: both carry the same ``pair`` token (the step and a random id) in ``meta``, and
``checkpoint.msgpack`` is written first. A run stopped between the two writes leaves a newer checkpoint
beside an older policy; ``policy_file`` then reads the policy from the checkpoint (which holds the networks
too), so a run folder always yields the networks of its checkpoint, and the next save writes the pair anew.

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
import numpy as np
from flax import serialization

from zmerge_jax.config import Config, ConfigError, from_dict, to_dict
from zmerge_jax.v2x import OBS_DIM

FORMAT = "zmerge-checkpoint"
VERSION = 1
OBS_LAYOUT = f"v2x-rsu8-ego4-nbr6x5-{OBS_DIM}"  # v2x.observe; change when the observation changes
CHECKPOINT_FILE = "checkpoint.msgpack"
POLICY_FILE = "policy.msgpack"


class CheckpointError(Exception):
    """A checkpoint that cannot be used: missing, corrupt, or made for something else."""


def _meta(cfg: Config, kind: str, step: int, pair: str) -> dict:
    return dict(format=FORMAT, version=VERSION, kind=kind, method=cfg.env.method, obs_layout=OBS_LAYOUT,
                obs_dim=OBS_DIM, step=int(step), saved_unix=time.time(), config=to_dict(cfg), pair=pair)


def _write_atomic(path: Path, payload: bytes) -> None:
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


def save(run_dir: str | Path, cfg: Config, train_state) -> Path:
    """Write ``checkpoint.msgpack`` and ``policy.msgpack`` of ``train_state`` into ``run_dir``."""
    run_dir = Path(run_dir)
    host = jax.device_get(train_state)
    step = int(host.step)
    pair = f"{step}-{uuid.uuid4().hex}"
    full = serialization.msgpack_serialize(
        {"meta": json.dumps(_meta(cfg, "train_state", step, pair)), "state": serialization.to_state_dict(host)})
    nets = {"actor": host.learner.actor, "q": host.learner.q}
    policy = serialization.msgpack_serialize(
        {"meta": json.dumps(_meta(cfg, "policy", step, pair)), "state": serialization.to_state_dict(nets)})
    _write_atomic(run_dir / CHECKPOINT_FILE, full)  # first: a stop between the two leaves the newer checkpoint
    _write_atomic(run_dir / POLICY_FILE, policy)
    return run_dir / CHECKPOINT_FILE


def _pair_of(path: Path) -> str | None:
    """The ``pair`` token of a checkpoint file, read from its meta alone (None if unreadable or absent): the
    meta is the map's first entry, so the state (the buffer, in a checkpoint) is not decoded."""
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
    if not full.is_file() or _pair_of(policy) == _pair_of(full):
        return policy
    warnings.warn(f"{policy} does not belong to {full} (a save was stopped between the two files): reading the "
                  f"policy from the checkpoint", RuntimeWarning, stacklevel=2)
    return full


def _read(path: Path) -> tuple[dict, dict]:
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


def _resolve(path: str | Path, name: str) -> Path:
    path = Path(path)
    return path / name if path.is_dir() else path


def read_config(meta: dict, path: Path) -> Config:
    try:
        return from_dict(Config, meta["config"])
    except (ConfigError, KeyError) as err:
        raise CheckpointError(f"{path}: its configuration does not load in this zmerge: {err}") from None


def check_method(meta: dict, method: str | None, path: Path) -> None:
    if method is not None and meta.get("method") != method:
        raise CheckpointError(f"{path} holds a {meta.get('method')!r} policy, not {method!r}")


def restore(run_dir: str | Path, template, method: str | None = None):
    """(meta, train state) from ``run_dir/checkpoint.msgpack``, shaped like ``template`` (a fresh state)."""
    path = _resolve(run_dir, CHECKPOINT_FILE)
    meta, state = _read(path)
    check_method(meta, method, path)
    try:
        restored = serialization.from_state_dict(jax.device_get(template), state)
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{path} does not fit this run's state (another network size, buffer or number of "
                              f"environments?): {err}") from None
    mismatch = [jax.tree_util.keystr(p) for (p, a), b in zip(jax.tree_util.tree_leaves_with_path(template),
                                                              jax.tree.leaves(restored))
                if np.shape(a) != np.shape(b)]
    if mismatch:
        raise CheckpointError(f"{path} does not fit this run's state: other shapes at {', '.join(mismatch[:3])}")
    return meta, restored


def load_policy(path: str | Path, method: str | None = None, capacity: int | None = None):
    """(Config, Policy) of a run folder or a ``policy.msgpack``/``checkpoint.msgpack`` file.

    The policy is ``policy(key, obs, state, params) -> HybridAction`` for one environment (the interface of
    ``zmerge_jax.agents.reference``), greedy over the method's allowed actions. ``method``, when given, must
    be the checkpoint's method.
    """
    from zmerge_jax.env import MergeEnv
    from zmerge_jax.training.pdqn import PDQN
    from zmerge_jax.training.train import greedy_policy

    path = Path(path)
    if path.is_dir():
        path = policy_file(path)
    meta, state = _read(path)
    check_method(meta, method, path)
    cfg = read_config(meta, path)
    nets = state["learner"] if meta.get("kind") == "train_state" else state
    agent = PDQN.from_config(cfg, OBS_DIM)
    template = agent.init(jax.random.PRNGKey(0))
    try:
        actor = serialization.from_state_dict(template.actor, nets["actor"])
        q = serialization.from_state_dict(template.q, nets["q"])
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: the networks do not match its configuration: {err}") from None
    env, _ = MergeEnv.from_config(cfg)
    return cfg, greedy_policy(agent, actor, q, env.limits, capacity or env.num_agents)
