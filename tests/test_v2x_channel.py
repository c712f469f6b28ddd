"""The V2X channel options: RSU update period, latency in steps, per-vehicle packet loss."""
import jax
import jax.numpy as jnp
import numpy as np

from zmerge_jax.v2x import NUM_RSU, V2XChannel

N = 6


def run_channel(params, period, latency, steps=12, loss=0.0, seed=0):
    p = params.replace(v2x=params.v2x.replace(packet_loss=jnp.float32(loss)))
    channel = V2XChannel.init(jnp.zeros((NUM_RSU,)), N, latency)
    update = jax.jit(lambda ch, k, rsu, t: ch.update(k, p, rsu, t, period, jnp.zeros((N,), bool)))
    received = []
    for t in range(1, steps + 1):
        rsu = jnp.full((NUM_RSU,), float(t))  # the RSU's fresh numbers at step t read "t"
        channel = update(channel, jax.random.PRNGKey(seed * 1000 + t), rsu, jnp.int32(t))
        received.append(np.asarray(channel.received[:, 0]))
    return np.stack(received)  # (steps, N)


def test_default_channel_delivers_every_step(small):
    _, params, _ = small
    got = run_channel(params, period=1, latency=0)
    np.testing.assert_array_equal(got[:, 0], np.arange(1, 13))


def test_period_and_latency(small):
    _, params, _ = small
    # Broadcast every 3 steps (t = 3, 6, 9, 12), delivered 2 steps late (t = 5, 8, 11).
    got = run_channel(params, period=3, latency=2)[:, 0]
    expected = [0, 0, 0, 0, 3, 3, 3, 6, 6, 6, 9, 9]
    np.testing.assert_array_equal(got, expected)


def test_packet_loss_keeps_the_last_value_per_vehicle(small):
    _, params, _ = small
    lossless = run_channel(params, period=1, latency=0, steps=200)
    lossy = run_channel(params, period=1, latency=0, steps=200, loss=0.5)
    stale = lossy != lossless
    assert 0.3 < stale.mean() < 0.7                      # about half of the updates are missed
    assert (lossy <= lossless).all()                     # a missed update keeps an older value
    assert (np.diff(lossy, axis=0) >= 0).all()           # never goes back to an older one
    assert not (stale == stale[:, :1]).all()             # vehicles miss different packets
    assert (run_channel(params, period=1, latency=0, steps=20, loss=1.0) == 0).all()  # total loss: initial value
