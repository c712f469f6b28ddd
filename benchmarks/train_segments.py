"""Where a training step goes: per-segment times of ``Trainer.train_step`` on a warm run, one process.

The training state is warmed up (buffer past ``learning_starts``, as ``train_throughput.py``); then each
segment of one step is jitted alone on that step's real inputs and timed call by call (best of ``--repeat``
calls, minus the dispatch of a jitted call that returns at once with the same arguments):

- ``pack``: the active AV slots gathered into ``capacity`` rows (``policy.pack_agents``, the observation rows);
- ``act``: the exploring policy on those rows (actor, Q-network, the profiler mask, the random draws);
- ``unpack``: the rows' actions scattered back to the slots (``make_action``);
- ``env``: every environment's step and metrics (``batching.step_envs`` via ``rollout.per_device``);
- ``transitions``: the packed rows of reward, next observation, done and vehicle ids;
- ``add``: ``buffer_add`` (the buffer donated, so it is updated in place as in the scan);
- ``sample``: ``buffer_sample`` of one batch;
- ``update``: ``PDQN.update`` on that batch (``updates_per_step`` times per step);

beside the whole step (``Trainer.run_chunk`` / ``chunk_steps``) and the gradient step alone in a ``lax.scan``
(``train_throughput.py``'s). The sum of the segments differs from the step by what XLA fuses or overlaps
across segments and by the scan's own overhead.

    python benchmarks/train_segments.py [--config configs/fast.yaml] [--set KEY=VALUE ...] [--repeat 30]
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _devices  # noqa: E402,F401  (--host-devices, before JAX starts)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from train_throughput import gradient_steps_alone, warm_state  # noqa: E402
from zmerge_jax import batching  # noqa: E402
from zmerge_jax.config import load_config  # noqa: E402
from zmerge_jax.policy import KEEP, make_action, pack_agents  # noqa: E402
from zmerge_jax.networks import NUM_PARAMS  # noqa: E402
from zmerge_jax.rollout import env_step_reduce, per_device  # noqa: E402
from zmerge_jax.training.buffer import Transition, buffer_add, buffer_sample  # noqa: E402
from zmerge_jax.training.train import Trainer, epsilon_at  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SEGMENTS = ("pack", "act", "unpack", "env", "transitions", "add", "sample", "update")


def best_call(fn, args, repeat: int, donate_first: bool = False) -> float:
    """Best wall time of ``fn(*args)`` over ``repeat`` calls; ``donate_first``: the first argument is donated,
    so each call gets the previous call's output."""
    out = jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeat):
        if donate_first:
            args = (out,) + tuple(args[1:])
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def segments(trainer: Trainer, ts, repeat: int) -> dict:
    """Seconds per call of each segment of one training step from ``ts`` (dispatch subtracted)."""
    cfg, env, agent = trainer.cfg, trainer.env, trainer.agent
    t = cfg.train
    key, k_act, k_env, k_upd = jax.random.split(ts.key, 4)
    eps = epsilon_at(cfg, ts.step)
    lrn = ts.learner
    cap = trainer.capacity
    n_flat = ts.env_state.agents.size

    def pack(obs, agents):
        idx, valid = pack_agents(agents, cap)
        rows = jnp.minimum(idx, n_flat - 1)
        return idx, rows, valid, obs.reshape(n_flat, obs.shape[-1])[rows]

    def act(lrn, obs_rows):
        return agent.explore(k_act, lrn.actor, lrn.q, obs_rows, eps, t.param_noise)

    def unpack(idx, kind_rows, x_rows, agents):
        kind = jnp.full((n_flat,), KEEP, jnp.int32).at[idx].set(kind_rows, mode="drop")
        x = jnp.zeros((n_flat, NUM_PARAMS), jnp.float32).at[idx].set(x_rows, mode="drop")
        return make_action(kind.reshape(agents.shape), x.reshape(agents.shape + (NUM_PARAMS,)), env.limits)

    def env_step(keys, env_state, action):
        def step_envs(keys, env_state, action, params):
            return batching.step_envs(env, keys, env_state, action, params, reduce=env_step_reduce(env))
        out = per_device(step_envs, trainer.sharding, replicated=(3,))(keys, env_state, action, trainer.params)
        return out[:5], {k: jnp.sum(v) for k, v in out[5].items()}

    def transitions(rows, obs_rows, kind_rows, x_rows, obs2, reward, done, info):
        flat = lambda a: a.reshape((-1,) + a.shape[2:])[rows]  # noqa: E731
        next_obs = jnp.where(info["truncated"][:, None, None], info["final_obs"], obs2)
        return Transition(obs=obs_rows, kind=kind_rows, x=x_rows, reward=flat(reward), next_obs=flat(next_obs),
                          terminal=flat(done), vehicle_id=flat(info["vehicle_id"]),
                          next_vehicle_id=flat(info["sim_state"].vehicles.vehicle_id))

    jit = jax.jit
    fns = dict(pack=jit(pack), act=jit(act), unpack=jit(unpack), env=jit(env_step), transitions=jit(transitions),
               add=jit(buffer_add, donate_argnums=0), sample=jit(lambda b, k: buffer_sample(b, k, t.batch_size)),
               update=jit(agent.update))
    idx, rows, valid, obs_rows = fns["pack"](ts.obs, ts.env_state.agents)
    kind_rows, x_rows = fns["act"](lrn, obs_rows)
    action = fns["unpack"](idx, kind_rows, x_rows, ts.env_state.agents)
    keys = jax.random.split(k_env, ts.obs.shape[0])
    (obs2, _, reward, done, info), _ = fns["env"](keys, ts.env_state, action)
    tr = fns["transitions"](rows, obs_rows, kind_rows, x_rows, obs2, reward, done, info)
    batch = fns["sample"](ts.buffer, k_upd)
    args = dict(pack=(ts.obs, ts.env_state.agents), act=(lrn, obs_rows),
                unpack=(idx, kind_rows, x_rows, ts.env_state.agents), env=(keys, ts.env_state, action),
                transitions=(rows, obs_rows, kind_rows, x_rows, obs2, reward, done, info),
                add=(jax.tree.map(jnp.copy, ts.buffer), tr, valid),  # a copy: donated, ``ts`` keeps its own
                sample=(ts.buffer, k_upd), update=(lrn, batch))
    noop = jit(lambda *a: jnp.zeros((), jnp.int32))
    out = {}
    for name in SEGMENTS:
        dispatch = best_call(noop, args[name], repeat)
        dt = best_call(fns[name], args[name], repeat, donate_first=name == "add")
        out[name] = max(dt - dispatch, 0.0)
        out[name + "_dispatch"] = dispatch
    out["update"] *= t.updates_per_step
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(ROOT / "configs" / "fast.yaml"))
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--repeat", type=int, default=30)
    parser.add_argument("--update-steps", type=int, default=200)
    parser.add_argument("--host-devices", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    trainer = Trainer(cfg)
    ts = warm_state(trainer, warm_chunks=1)
    seg = segments(trainer, ts, args.repeat)
    t0 = time.perf_counter()
    chunk = jax.block_until_ready(trainer.run_chunk(ts))
    best_chunk = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        chunk = jax.block_until_ready(trainer.run_chunk(ts))
        best_chunk = min(best_chunk, time.perf_counter() - t0)
    del chunk
    step = best_chunk / cfg.train.chunk_steps
    upd = 1.0 / gradient_steps_alone(trainer, ts, args.update_steps, 3)
    total = sum(seg[n] for n in SEGMENTS)
    if args.json:
        print(json.dumps(dict(config=args.config, overrides=args.overrides, segments_s=seg, step_s=step,
                              gradient_step_alone_s=upd), indent=2))
        return
    print(f"{Path(args.config).name} {' '.join(args.overrides)}: {cfg.train.num_envs} envs, capacity {trainer.capacity} rows, "
          f"updates_per_step {cfg.train.updates_per_step}")
    for n in SEGMENTS:
        print(f"  {n:12s} {seg[n] * 1e3:7.3f} ms  ({100 * seg[n] / total:4.1f} %; dispatch {seg[n + '_dispatch'] * 1e3:.3f} ms subtracted)")
    print(f"  {'sum':12s} {total * 1e3:7.3f} ms; training step in the chunk {step * 1e3:.3f} ms; "
          f"gradient step alone (scan) {upd * 1e3:.3f} ms; ratio {cfg.train.updates_per_step * upd / step:.2f}")


if __name__ == "__main__":
    main()
