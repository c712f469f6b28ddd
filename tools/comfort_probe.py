"""Why do the AVs accelerate hard? The policy's choices against the executed acceleration (issue 15, comfort).

Runs a trained policy (or a reference policy) in the fast simulator on a few fresh roads and prints, for the AV
agents past the warm-up zone (x > road.warmup_end, as metrics' ``av_past_warmup_*``): the share of each checked
discrete action, the share of AV-steps with |a| above ``metrics.acceptable_accel`` by checked action, where the
accelerate action's continuous parameter lies (at the bounds?), how often the executed acceleration changes
sign from one step to the next, and the mean |jerk|. Scratch measurement, not a test:

    python tools/comfort_probe.py --checkpoint runs/fast-zmerge --envs 4 --steps 1500
    python tools/comfort_probe.py --policy rule --config configs/fast.yaml --envs 4 --steps 1500
"""
from __future__ import annotations

import argparse
import json

import jax
import numpy as np

from zmerge_jax.config import Config, apply_overrides, from_dict, load_config, to_dict
from zmerge_jax.env import MergeEnv
from zmerge_jax.methods import ACCELERATE, ACTION_NAMES, KEEP
from zmerge_jax.rollout import env_scan_body


def record(state, action, info, next_state):
    v = info["sim_state"].vehicles
    return dict(kind=action.kind, accel_param=action.accel, checked=info["checked_kind"], agents=state.agents,
                a=v.accel, x=v.x, is_av=v.is_av, active=v.active, v=v.v)


def probe(cfg: Config, policy, envs: int, steps: int, seed: int) -> dict:
    env, params = MergeEnv.from_config(cfg)
    k_reset, k_run = jax.random.split(jax.random.PRNGKey(seed))
    carry = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, envs), params)

    def run(c, k):
        return jax.lax.scan(env_scan_body(env, policy, params, record), c, jax.random.split(k, steps))[1][1]

    rec = jax.device_get(jax.jit(jax.vmap(run))(carry, jax.random.split(k_run, envs)))
    r = {k: np.asarray(v) for k, v in rec.items()}  # (E, T, N)
    who = r["agents"] & r["active"] & r["is_av"] & (r["x"] > cfg.road.warmup_end)
    absa = np.abs(r["a"])
    thr = cfg.metrics.acceptable_accel
    out = dict(av_steps=int(who.sum()), share_above_pct=100.0 * float((absa[who] > thr).mean()))
    for k, name in enumerate(ACTION_NAMES):
        sel = who & (r["checked"] == k)
        out[f"share_{name}_pct"] = 100.0 * float(sel.sum()) / max(int(who.sum()), 1)
        out[f"above_among_{name}_pct"] = 100.0 * float((absa[sel] > thr).mean()) if sel.any() else None
        out[f"above_from_{name}_pct_of_all"] = 100.0 * float((absa[sel] > thr).sum()) / max(int(who.sum()), 1)
    acc = who & (r["checked"] == ACCELERATE)
    if acc.any():
        p = r["accel_param"][acc]
        lo, hi = cfg.agent.accel_min, cfg.agent.accel_max
        out["accel_param_quantiles"] = np.percentile(p, [5, 25, 50, 75, 95]).round(2).tolist()
        out["accel_param_at_max_pct"] = 100.0 * float((p >= hi - 0.05).mean())
        out["accel_param_at_min_pct"] = 100.0 * float((p <= lo + 0.05).mean())
        out["executed_accel_quantiles_accelerate"] = np.percentile(r["a"][acc], [5, 25, 50, 75, 95]).round(2).tolist()
        out["executed_minus_param_median_accelerate"] = float(np.median(r["a"][acc] - np.clip(p, lo, hi)))
    out["executed_accel_quantiles"] = np.percentile(r["a"][who], [5, 25, 50, 75, 95]).round(2).tolist()
    both = who[:, 1:] & who[:, :-1]
    a0, a1 = r["a"][:, :-1], r["a"][:, 1:]
    flip = both & (np.sign(a0) != np.sign(a1)) & (np.abs(a0) > thr) & (np.abs(a1) > thr)
    out["hard_sign_flip_pct"] = 100.0 * float(flip.sum()) / max(int(both.sum()), 1)
    out["mean_abs_jerk"] = float(np.abs(a1 - a0)[both].mean() / cfg.sim.step_length) if both.any() else None
    k0, k1 = r["checked"][:, :-1], r["checked"][:, 1:]
    out["kind_switch_pct"] = 100.0 * float((both & (k0 != k1)).sum()) / max(int(both.sum()), 1)
    # where the jerk comes from: the summed |da| of steps that switch the discrete action, and of the others
    da = np.abs(a1 - a0)
    total = max(float(da[both].sum()), 1e-9)
    out["jerk_share_from_kind_switch_pct"] = 100.0 * float(da[both & (k0 != k1)].sum()) / total
    out["jerk_share_from_keep_to_keep_pct"] = 100.0 * float(da[both & (k0 == k1) & (k0 == KEEP)].sum()) / total
    out["jerk_share_from_accelerate_to_accelerate_pct"] = 100.0 * float(
        da[both & (k0 == k1) & (k0 == ACCELERATE)].sum()) / total
    out["av_speed_mean"] = float(r["v"][who].mean())
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint")
    ap.add_argument("--policy", default=None)
    ap.add_argument("--config", default="configs/fast.yaml")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--envs", type=int, default=4)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=1000003)
    ap.add_argument("--pr", type=float, default=0.6)
    a = ap.parse_args(argv)
    sets = [f"traffic.penetration_rate={a.pr}"] + a.set
    if a.checkpoint:
        from zmerge_jax.policy import load_policy
        trained, policy = load_policy(a.checkpoint)
        cfg = from_dict(Config, apply_overrides(to_dict(trained), sets))
    else:
        from zmerge_jax.agents.reference import POLICIES
        cfg = load_config(a.config, sets)
        policy = POLICIES[a.policy](MergeEnv.from_config(cfg)[0])
    print(json.dumps(probe(cfg, policy, a.envs, a.steps, a.seed), indent=1))


if __name__ == "__main__":
    main()
