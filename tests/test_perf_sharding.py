"""The sharded ``ChunkedRollout`` and ``rollout`` (``shard_map`` over two CPU devices) equal the unsharded ones.

Each run is a subprocess, because the number of CPU devices is fixed when JAX starts (as in
``test_training.test_sharding_over_two_cpu_devices_gives_the_same_loss``).
"""
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent("""
    import sys
    import jax, numpy as np
    from zmerge_jax.agents.reference import random_policy
    from zmerge_jax.config import load_config
    from zmerge_jax.env import MergeEnv
    from zmerge_jax.rollout import ChunkedRollout, rollout
    cfg = load_config(sys.argv[1], ["traffic.max_vehicles=32", "env.episode_steps=50"])
    env, params = MergeEnv.from_config(cfg)
    out = {}
    for name, kw in (("sim", {}), ("env", dict(env=env, policy=random_policy(env)))):
        roll = ChunkedRollout(env.sim, params, 4, 40, record_env0=True, **kw)
        state = roll.reset(jax.random.PRNGKey(0))
        for i in range(2):
            state, sums, traj0 = roll.run_chunk(state, jax.random.PRNGKey(1 + i))
        sharded = roll.sharding is not None
        for part, tree in (("state", state), ("sums", sums), ("traj0", traj0)):
            leaves = jax.tree_util.tree_leaves_with_path(tree)
            out.update({f"{name}/{part}" + jax.tree_util.keystr(p): np.asarray(a) for p, a in leaves})
    final, metrics = rollout(env.sim, jax.random.PRNGKey(3), params, 4, 40)
    for part, tree in (("state", final), ("metrics", metrics)):
        out.update({f"rollout/{part}" + jax.tree_util.keystr(p): np.asarray(a)
                    for p, a in jax.tree_util.tree_leaves_with_path(tree)})
    np.savez(sys.argv[2], devices=len(jax.devices()), sharded=sharded, **out)
""")


def _run(devices: int, out: Path) -> dict:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(ROOT / "configs" / "default.yaml"), str(out)],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return dict(np.load(out))


def test_sharded_rollout_equals_unsharded(tmp_path):
    one, two = _run(1, tmp_path / "one.npz"), _run(2, tmp_path / "two.npz")
    assert int(one.pop("devices")) == 1 and int(two.pop("devices")) == 2
    assert not one.pop("sharded") and two.pop("sharded")
    assert set(one) == set(two)
    for k, a in one.items():
        b = two[k]
        assert a.shape == b.shape and a.dtype == b.dtype, k
        if a.dtype.kind == "f":
            # Sums over environments add in another order across two devices, and XLA compiles the per-device
            # program for a smaller batch, which moves a few float results by an ulp (measured: at most 6e-8
            # here); everything discrete (lanes, slots, counts, masks) is equal.
            # rollout keeps each environment's per-step jerk: an ulp of a speed there is |dv| / dt^2 (measured:
            # 1.9e-4 on a jerk sum of 5.2, on two devices)
            tol = dict(rtol=1e-4, atol=1e-3) if k.startswith("rollout/metrics") else dict(rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(a, b, err_msg=k, **tol)
        else:
            np.testing.assert_array_equal(a, b, err_msg=k)
