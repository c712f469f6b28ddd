"""The trainer's checkpoint: the whole training state for ``--resume`` (the policy file: ``zmerge_jax.policy``).

A run folder holds ``checkpoint.msgpack`` (everything: networks, optimisers, buffer, environments, PRNG key,
step) and ``policy.msgpack`` (the networks only, ``zmerge_jax.policy.save_policy``). Both files have the
format of ``zmerge_jax.policy`` (``{"meta", "state"}``, written atomically, checked on loading); a policy
is loaded with ``zmerge_jax.policy.load_policy``, from either file. The two files are a pair (one ``pair``
token, the checkpoint written first; ``zmerge_jax.policy.policy_file`` says which one a folder's policy is
read from).
"""
from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
from flax import serialization

from zmerge_jax.config import Config
from zmerge_jax.policy import (CHECKPOINT_FILE, POLICY_FILE, CheckpointError, check_method, encode, file_meta,
                               new_pair, policy_file, read_file, save_policy, write_atomic)

__all__ = ["CHECKPOINT_FILE", "POLICY_FILE", "CheckpointError", "policy_file", "restore", "save"]


def save(run_dir: str | Path, cfg: Config, train_state) -> Path:
    """Write ``checkpoint.msgpack`` and ``policy.msgpack`` of ``train_state`` into ``run_dir``."""
    run_dir = Path(run_dir)
    host = jax.device_get(train_state)
    step = int(host.step)
    pair = new_pair(step)
    write_atomic(run_dir / CHECKPOINT_FILE, encode(file_meta(cfg, "train_state", step, pair), host))
    # second: a stop between the two leaves the newer checkpoint, which policy_file then reads
    save_policy(run_dir, cfg, host.learner.actor, host.learner.q, step, pair)
    return run_dir / CHECKPOINT_FILE


def _resolve(path: str | Path, name: str) -> Path:
    path = Path(path)
    return path / name if path.is_dir() else path


def restore(run_dir: str | Path, template, method: str | None = None):
    """(meta, train state) from ``run_dir/checkpoint.msgpack``, shaped like ``template`` (a fresh state)."""
    path = _resolve(run_dir, CHECKPOINT_FILE)
    meta, state = read_file(path)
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
