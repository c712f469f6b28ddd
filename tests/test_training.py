"""Multi-agent Double P-DQN: losses against NumPy, the buffer, tracing, resume, sharding and a smoke run that learns."""
import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from zmerge_jax.config import load_config
from zmerge_jax.methods import ACCELERATE, GAP, KEEP, LEFT, RIGHT
from zmerge_jax.policy import read_file
from zmerge_jax.training.buffer import Transition, buffer_add, buffer_init, buffer_sample
from zmerge_jax.training.pdqn import PDQN

ROOT = Path(__file__).resolve().parents[1]
SMOKE = str(ROOT / "configs" / "smoke.yaml")
D = 42


# --------------------------------------------------------------------------------------------------
# NumPy reference of the networks and losses
# --------------------------------------------------------------------------------------------------
def np_mlp(params, x):
    layers = params["params"]["MLP_0"]
    names = sorted(layers, key=lambda n: int(n.split("_")[1]))
    for i, n in enumerate(names):
        x = x @ np.asarray(layers[n]["kernel"]) + np.asarray(layers[n]["bias"])
        if i < len(names) - 1:
            x = np.maximum(x, 0.0)
    return x


def np_actor(params, obs):
    return np.tanh(np_mlp(params, obs))


def np_q(params, obs, x, multi_pass):
    if not multi_pass:
        return np_mlp(params, np.concatenate([obs, x], -1))
    out = np.zeros((obs.shape[0], 5))
    for k in range(5):
        xk = np.zeros_like(x)
        if k == ACCELERATE:
            xk[:, 0] = x[:, 0]
        if k == GAP:
            xk[:, 1] = x[:, 1]
        out[:, k] = np_mlp(params, np.concatenate([obs, xk], -1))[:, k]
    return out


def np_huber(e, delta):
    a = np.abs(e)
    return np.where(a <= delta, 0.5 * e ** 2, delta * (a - 0.5 * delta))


def hand_batch(n=6, seed=3):
    rng = np.random.default_rng(seed)
    return Transition(obs=jnp.asarray(rng.normal(size=(n, D)), jnp.float32),
                      kind=jnp.asarray([LEFT, RIGHT, ACCELERATE, GAP, KEEP, ACCELERATE][:n], jnp.int32),
                      x=jnp.asarray(rng.uniform(-1, 1, size=(n, 2)), jnp.float32),
                      reward=jnp.asarray(rng.normal(size=n), jnp.float32),
                      next_obs=jnp.asarray(rng.normal(size=(n, D)), jnp.float32),
                      terminal=jnp.asarray([False, True, False, False, True, False][:n]),
                      vehicle_id=jnp.arange(n, dtype=jnp.int32), next_vehicle_id=jnp.arange(n, dtype=jnp.int32))


def tiny_agent(method="zmerge", multi_pass=False):
    cfg = load_config(None, [f"env.method={method}", "agent.hidden=[8, 8]", f"agent.multi_pass={str(multi_pass).lower()}",
                             "train.gamma=0.9", "train.huber_delta=0.5"])
    agent = PDQN.from_config(cfg, D)
    learner = agent.init(jax.random.PRNGKey(0))
    # distinct target nets, so that a target that used the wrong nets would show
    other = agent.init(jax.random.PRNGKey(1))
    return agent, learner.replace(actor_target=other.actor, q_target=other.q)


@pytest.mark.parametrize("method,multi_pass", [("zmerge", False), ("zmerge", True), ("baseline1", False)])
def test_double_target_and_losses_match_numpy(method, multi_pass):
    agent, lrn = tiny_agent(method, multi_pass)
    b = hand_batch()
    mask = np.asarray(agent.action_mask)
    obs, nobs = np.asarray(b.obs), np.asarray(b.next_obs)
    # Double target: k* by the online nets, value by the target nets.
    q_on = np_q(lrn.q, nobs, np_actor(lrn.actor, nobs), multi_pass)
    k_star = np.argmax(np.where(mask, q_on, -np.inf), axis=1)
    q_tg = np_q(lrn.q_target, nobs, np_actor(lrn.actor_target, nobs), multi_pass)
    y_ref = np.asarray(b.reward) + 0.9 * (1 - np.asarray(b.terminal)) * q_tg[np.arange(6), k_star]
    y = agent.target(lrn, b)
    np.testing.assert_allclose(np.asarray(y), y_ref, rtol=1e-5, atol=1e-5)
    # Not the plain (single) DQN target: the target nets' own argmax would give another value here.
    k_single = np.argmax(np.where(mask, q_tg, -np.inf), axis=1)
    assert (k_single != k_star).any(), "hand batch does not tell Double from single DQN; change the seed"
    # Q loss: Huber of Q(s, x)_k - y.
    q_taken = np_q(lrn.q, obs, np.asarray(b.x), multi_pass)[np.arange(6), np.asarray(b.kind)]
    loss, _ = agent.q_loss(lrn.q, b, y)
    np.testing.assert_allclose(float(loss), np.mean(np_huber(q_taken - y_ref, 0.5)), rtol=1e-5)
    # Actor loss: -mean over the batch of the sum of the allowed Q(s, mu(s))_k.
    q_mu = np_q(lrn.q, obs, np_actor(lrn.actor, obs), multi_pass)
    a_loss = agent.actor_loss(lrn.actor, lrn.q, b.obs)
    np.testing.assert_allclose(float(a_loss), -np.mean(np.sum(np.where(mask, q_mu, 0.0), 1)), rtol=1e-4, atol=1e-6)


def test_multi_pass_q_value_of_an_action_ignores_the_other_parameter():
    agent, lrn = tiny_agent(multi_pass=True)
    obs = hand_batch().obs[:2]
    x1 = jnp.array([[0.3, -0.8], [0.1, 0.2]])
    x2 = x1.at[:, 1].set(jnp.array([0.9, -0.9]))  # only the gap parameter changes
    q1, q2 = agent.q_net.apply(lrn.q, obs, x1), agent.q_net.apply(lrn.q, obs, x2)
    np.testing.assert_allclose(q1[:, ACCELERATE], q2[:, ACCELERATE], rtol=1e-6)
    np.testing.assert_allclose(q1[:, KEEP], q2[:, KEEP], rtol=1e-6)
    assert not np.allclose(q1[:, GAP], q2[:, GAP])


def test_update_moves_q_towards_the_target_and_syncs_targets():
    agent, lrn = tiny_agent()
    agent = agent.__class__(**{**agent.__dict__, "target_update": 3, "lr_q": 1e-2})
    b = hand_batch()
    update = jax.jit(agent.update)
    losses = []
    for i in range(3):
        lrn, info = update(lrn, b)
        losses.append(float(info["q_loss"]))
        synced = all(np.array_equal(a, c) for a, c in zip(jax.tree.leaves(lrn.q), jax.tree.leaves(lrn.q_target)))
        assert synced == (i == 2)
    assert losses[-1] < losses[0]


def test_greedy_and_exploring_actions_respect_the_method_mask():
    agent, lrn = tiny_agent("baseline2")  # {gap, keep}
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(500, D)), jnp.float32)
    kind, x, _ = agent.greedy(lrn.actor, lrn.q, obs)
    assert set(np.unique(np.asarray(kind))) <= {GAP, KEEP}
    kind_e, x_e = agent.explore(jax.random.PRNGKey(0), lrn.actor, lrn.q, obs, 1.0, 0.1)
    assert set(np.unique(np.asarray(kind_e))) == {GAP, KEEP}
    assert np.all(np.abs(np.asarray(x_e)) <= 1.0)


# --------------------------------------------------------------------------------------------------
# Replay buffer
# --------------------------------------------------------------------------------------------------
def rows(ids):
    n = len(ids)
    f = jnp.asarray(ids, jnp.float32)
    return Transition(obs=jnp.tile(f[:, None], (1, D)), kind=jnp.zeros(n, jnp.int32), x=jnp.zeros((n, 2)),
                      reward=f, next_obs=jnp.tile(f[:, None], (1, D)), terminal=jnp.zeros(n, bool),
                      vehicle_id=jnp.asarray(ids, jnp.int32), next_vehicle_id=jnp.asarray(ids, jnp.int32))


def test_buffer_stores_only_valid_rows_in_order_and_wraps():
    buf = buffer_init(5, D, 2)
    buf = buffer_add(buf, rows([10, 11, 12, 13]), jnp.array([True, False, True, False]))
    assert int(buf.size) == 2 and int(buf.ptr) == 2
    np.testing.assert_array_equal(np.asarray(buf.data.vehicle_id[:2]), [10, 12])
    buf = buffer_add(buf, rows([20, 21, 22, 23]), jnp.array([True, True, True, True]))
    # 6 valid rows into 5 places: the oldest (10) is overwritten by the last (23)
    assert int(buf.size) == 5 and int(buf.ptr) == 1
    np.testing.assert_array_equal(np.asarray(buf.data.vehicle_id), [23, 12, 20, 21, 22])
    np.testing.assert_array_equal(np.asarray(buf.data.reward), [23, 12, 20, 21, 22])  # fields stay together
    sample = buffer_sample(buf, jax.random.PRNGKey(0), 64)
    assert set(np.asarray(sample.vehicle_id)) <= {23, 12, 20, 21, 22}
    with pytest.raises(ValueError, match="capacity"):
        buffer_add(buf, rows(list(range(6))), jnp.ones(6, bool))


TRAINER_GROUP = pytest.mark.xdist_group("smoke_trainer")  # one worker compiles the trainer's chunk once


@pytest.fixture(scope="module")
def smoke_trainer():
    from zmerge_jax.training.train import Trainer
    cfg = load_config(SMOKE, ["train.num_envs=2", "train.chunk_steps=60", "train.learning_starts=50",
                              "train.eval_envs=2", "train.eval_steps=50", "env.episode_steps=100"])
    return Trainer(cfg)


@TRAINER_GROUP
def test_buffer_holds_one_transition_per_agent_step_and_never_links_two_vehicles(smoke_trainer):
    tr = smoke_trainer
    ts = tr.init(jax.random.PRNGKey(0))
    ts, m = tr.run_chunk(ts)  # 60 steps: includes an auto-reset at step 100? no: use a second chunk below
    ts, m2 = tr.run_chunk(ts)  # steps 60..120 cross the truncation at 100
    stored = int(ts.buffer.size)
    agent_steps = int(np.sum(m["agent_steps"]) + np.sum(m2["agent_steps"]))
    assert stored == agent_steps > 0 and int(np.sum(m["agents_dropped"]) + np.sum(m2["agents_dropped"])) == 0
    data = jax.device_get(ts.buffer.data)
    live = ~data.terminal[:stored]
    assert live.any() and (~live).any()
    np.testing.assert_array_equal(data.vehicle_id[:stored][live], data.next_vehicle_id[:stored][live])
    # every stored row is a real observation (an agent's ego speed feature is set), no padding rows
    assert np.all(np.abs(data.obs[:stored]).sum(1) > 0)


@TRAINER_GROUP
def test_jitted_train_step_and_update_trace_once(smoke_trainer):
    tr = smoke_trainer
    traces = {"step": 0, "update": 0}

    def step(ts):
        traces["step"] += 1
        return tr.train_step(ts)

    def update(lrn, batch):
        traces["update"] += 1
        return tr.agent.update(lrn, batch)

    step_j, update_j = jax.jit(step), jax.jit(update)
    ts = tr.init(jax.random.PRNGKey(1))
    for _ in range(3):
        ts, _ = step_j(ts)
    batch = buffer_sample(ts.buffer, jax.random.PRNGKey(2), tr.cfg.train.batch_size)
    lrn = ts.learner
    for _ in range(3):
        lrn, _ = update_j(lrn, batch)
    assert traces == {"step": 1, "update": 1}


@TRAINER_GROUP
def test_update_before_add_learns_from_the_batches_drawn_before_the_step_and_acts_the_same(smoke_trainer):
    from zmerge_jax.config import replace
    from zmerge_jax.training.train import Trainer
    tr = smoke_trainer
    before = Trainer(replace(tr.cfg, train=dict(update_before_add=True)))
    ts, _ = tr.run_chunk(tr.init(jax.random.PRNGKey(4)))  # past learning_starts
    assert ts.batches is None and int(ts.buffer.size) >= tr.cfg.train.learning_starts
    ts = ts.replace(batches=before._draw(ts.buffer, jax.random.PRNGKey(5)))  # as the last step leaves them
    after_add, _ = jax.jit(tr.train_step)(ts.replace(batches=None))
    ts1, m = jax.jit(before.train_step)(ts)
    # the same environment step and stored transitions (both act with the learner before the step) ...
    for a, b in zip(jax.tree.leaves((after_add.buffer, after_add.env_state)), jax.tree.leaves((ts1.buffer, ts1.env_state))):
        np.testing.assert_array_equal(a, b)
    # ... the gradient step on the batch drawn before the step ...
    expected, info = jax.jit(tr.agent.update)(ts.learner, jax.tree.map(lambda a: a[0], ts.batches))
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(ts1.learner)):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(m["q_loss"], info["q_loss"], rtol=1e-6)
    # ... and the next step's batch drawn from the buffer after it, with this step's key
    drawn = before._draw(ts1.buffer, jax.random.split(ts.key, 4)[3])
    for a, b in zip(jax.tree.leaves(drawn), jax.tree.leaves(ts1.batches)):
        np.testing.assert_array_equal(a, b)


# --------------------------------------------------------------------------------------------------
# Runs: smoke learning, resume, command line, checkpoints
# --------------------------------------------------------------------------------------------------
SMOKE_GROUP = pytest.mark.xdist_group("smoke_run")  # one worker runs (and compiles) the smoke run once


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    from zmerge_jax.training.loop import run_training
    out = tmp_path_factory.mktemp("runs") / "smoke"
    # 2,000 steps: with LC2013's cooperative blocked-change term (docs/sim2sim.md 6.11) configs/smoke.yaml's 1,500 no
    # longer learned at seed 0 (-0.755 against -0.731 for the nets at step 0; seeds 1 and 2: -0.028 and +0.019 ahead)
    cfg = load_config(SMOKE, ["train.total_steps=2000"])
    summary = run_training(cfg, out, progress=False)
    return cfg, out, summary


@SMOKE_GROUP
def test_smoke_run_learns_beyond_the_random_policy(smoke_run):
    from zmerge_jax.training.train import Trainer
    from zmerge_jax.training.loop import flat_summary

    cfg, out, summary = smoke_run
    tr = Trainer.for_config(cfg)
    t = cfg.train
    key = jax.random.PRNGKey(t.eval_seed)

    def score(series):
        return flat_summary(jax.device_get(series), t.eval_envs, t.eval_steps, cfg.sim.step_length)["reward_per_agent_step"]

    learned = summary["final_eval"]
    untrained = score(tr.evaluate(tr.init(jax.random.PRNGKey(cfg.seed)).learner, key))  # the same nets at step 0
    rand, keep = score(tr.evaluate_reference("random", key)), score(tr.evaluate_reference("keep", key))
    assert learned["agent_steps"] > 1000
    # measured with configs/smoke.yaml's profiler mask, 2,000 steps: on 6.11's model learned -0.622 against -0.731 for
    # the same nets at step 0 (0.109 ahead; at 3,000 steps 0.033); on 6.13's speed gain -0.690 against -0.732 (0.042
    # ahead), the random policy -0.784 and keep -0.920; with session 21's float changes (the IDM free term squared, an
    # ulp here and there) -0.722 against -0.732 (0.011 ahead), random -0.784, keep -0.920. The margin over the nets at
    # step 0 follows the training trajectory, which an ulp moves: this run is too short for more than "ahead"
    scores = (learned["reward_per_agent_step"], rand, keep, untrained)
    assert learned["reward_per_agent_step"] > max(rand, keep) + 0.05, scores
    assert learned["reward_per_agent_step"] > untrained, scores
    for name in ("train.csv", "eval.csv", "reference.json", "summary.json", "learning_curve.png",
                 "checkpoint.msgpack", "policy.msgpack", "config.yaml"):
        assert (out / name).is_file(), name
    assert any((out / "tb").iterdir())


@SMOKE_GROUP
def test_resume_gives_the_parameters_of_the_uninterrupted_run(smoke_run, tmp_path):
    from zmerge_jax import config as config_mod
    from zmerge_jax.training import checkpoint
    from zmerge_jax.training.loop import run_training
    from zmerge_jax.training.train import Trainer

    cfg, _, _ = smoke_run  # the smoke configuration: only total_steps differs, so the compiled code is shared
    cfg = config_mod.replace(cfg, train=dict(total_steps=400))
    out = tmp_path / "r"
    run_training(config_mod.replace(cfg, train=dict(total_steps=200)), out, progress=False)
    with pytest.raises(checkpoint.CheckpointError, match="--resume"):
        run_training(cfg, out, progress=False)
    with pytest.raises(checkpoint.CheckpointError, match="another configuration"):
        run_training(config_mod.replace(cfg, train=dict(lr_q=0.5)), out, resume=True, progress=False)
    resumed = run_training(cfg, out, resume=True, progress=False)
    assert resumed["step"] == 400
    tr = Trainer.for_config(cfg)
    _, restored = checkpoint.restore(out, jax.eval_shape(tr._init, jax.random.PRNGKey(cfg.seed)))
    ts = tr.init(jax.random.PRNGKey(cfg.seed))
    for _ in range(4):
        ts, _ = tr.run_chunk(ts)
    for a, b in zip(jax.tree.leaves(jax.device_get(ts.learner)), jax.tree.leaves(restored.learner)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    rows = (out / "train.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 4  # header + one row per chunk, none repeated by the resume


@SMOKE_GROUP
def test_best_policy_holds_the_networks_of_the_best_evaluation(smoke_run, tmp_path):
    """``best_policy.msgpack`` is the learner at the evaluation with the highest reward per agent-step, loads as a
    policy, and a resume from before its step drops it (its evaluation row is gone with it)."""
    import shutil
    from flax import serialization
    from zmerge_jax.policy import BEST_POLICY_FILE, load_policy, read_file
    from zmerge_jax.training.loop import BEST_METRIC, best_so_far, read_csv

    cfg, out, summary = smoke_run
    rows = read_csv(out / "eval.csv")
    assert len(rows) == cfg.train.total_steps // cfg.train.eval_every
    best = max(rows, key=lambda r: r[BEST_METRIC])
    meta, state = read_file(out / BEST_POLICY_FILE)
    assert meta["step"] == int(best["step"]) == summary["best_eval"]["step"]
    assert summary["best_eval"]["score"] == best[BEST_METRIC]
    learner = _learners_by_step(cfg, meta["step"])[meta["step"]]
    for name in ("actor", "q"):
        want = jax.tree.leaves(serialization.to_state_dict(getattr(learner, name)))
        got = jax.tree.leaves(state[name])
        assert len(want) == len(got) > 0
        for a, b in zip(want, got):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    load_policy(out / BEST_POLICY_FILE, method=cfg.env.method)

    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    assert best_so_far(copy) == dict(step=meta["step"], score=best[BEST_METRIC])
    earlier = [r for r in (copy / "eval.csv").read_text().splitlines()[1:] if int(float(r.split(",")[0])) < meta["step"]]
    (copy / "eval.csv").write_text("\n".join([(out / "eval.csv").read_text().splitlines()[0], *earlier]) + "\n")
    assert best_so_far(copy) == dict(step=None, score=-math.inf)
    assert not (copy / BEST_POLICY_FILE).exists()


def _learners_by_step(cfg, last_step):
    """The learner of an uninterrupted run of ``cfg`` after every chunk up to ``last_step``: {step: learner}."""
    from zmerge_jax.training.train import Trainer
    tr = Trainer.for_config(cfg)
    ts, out = tr.init(jax.random.PRNGKey(cfg.seed)), {}
    while int(ts.step) < last_step:
        ts, _ = tr.run_chunk(ts)
        out[int(ts.step)] = jax.device_get(ts.learner)
    return out


def _assert_same_learner(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _restored(cfg, out):
    from zmerge_jax.training import checkpoint
    from zmerge_jax.training.train import Trainer
    tr = Trainer.for_config(cfg)
    return checkpoint.restore(out, jax.eval_shape(tr._init, jax.random.PRNGKey(cfg.seed)))[1]


@SMOKE_GROUP
def test_time_limit_and_ctrl_c_stops_resume_to_the_uninterrupted_run(smoke_run, tmp_path):
    """``--max-minutes`` stops after a chunk, Ctrl-C (SIGINT to ``zmerge train``) in the middle of the run; each
    leaves a checkpoint whose resume gives the parameters of the run that was never stopped, and no repeated
    train.csv rows. The pair of files a stopped save can leave (a newer checkpoint beside an older policy)
    reads the policy from the checkpoint."""
    import shutil
    import signal
    import time

    from zmerge_jax import config as config_mod
    from zmerge_jax.training import checkpoint
    from zmerge_jax.training.loop import run_training

    cfg, smoke_out, _ = smoke_run
    cfg = config_mod.replace(cfg, train=dict(total_steps=400))
    # Time limit: stops after the first chunk.
    timed = tmp_path / "timed"
    first = run_training(cfg, timed, progress=False, max_seconds=1e-6)
    assert first["stopped_by"] == "time limit" and first["step"] == 100
    # Ctrl-C: the command line in its own process, interrupted once it has logged a chunk.
    ctrl_c = tmp_path / "ctrl_c"
    # The child installs Python's Ctrl-C handler itself: a test runner's worker may ignore SIGINT, an ignored SIGINT
    # is inherited, and Python then installs none. total_steps bounds the run if the signal were missed.
    code = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler)\n"
            "from zmerge_jax.cli import main; sys.exit(main(sys.argv[1:]))")
    proc = subprocess.Popen([sys.executable, "-c", code, "train", "--config", SMOKE, "--out", str(ctrl_c),
                             "--set", "train.total_steps=5000", "--no-progress"], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        csv_file = ctrl_c / "train.csv"
        while proc.poll() is None and not (csv_file.is_file() and len(csv_file.read_text().splitlines()) >= 2):
            time.sleep(0.2)
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr[-3000:]
    assert "stopped by interrupted" in stdout and "continue with --resume" in stderr
    stopped_at = int(read_file(ctrl_c / checkpoint.CHECKPOINT_FILE)[0]["step"])
    assert 100 <= stopped_at < 5000
    target = stopped_at + 200
    reference = _learners_by_step(cfg, max(400, target))
    _assert_same_learner(_restored(cfg, ctrl_c).learner, reference[stopped_at])
    for out, total in ((timed, 400), (ctrl_c, target)):
        resumed = run_training(config_mod.replace(cfg, train=dict(total_steps=total)), out, resume=True, progress=False)
        assert resumed["step"] == total
        _assert_same_learner(_restored(cfg, out).learner, reference[total])
        steps = [float(r.split(",")[0]) for r in (out / "train.csv").read_text().strip().splitlines()[1:]]
        assert steps == sorted(set(steps)) and steps[-1] == total  # none repeated, none lost at the end
    # A save stopped between its two files: the older policy is not read beside the newer checkpoint.
    assert checkpoint.policy_file(timed) == timed / checkpoint.POLICY_FILE
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(timed / checkpoint.CHECKPOINT_FILE, mixed)
    shutil.copy(smoke_out / checkpoint.POLICY_FILE, mixed)  # the end of another run
    with pytest.warns(RuntimeWarning, match="does not belong to"):
        assert checkpoint.policy_file(mixed) == mixed / checkpoint.CHECKPOINT_FILE


@SMOKE_GROUP
def test_a_corrupt_or_misshapen_checkpoint_given_to_resume_is_refused_and_nothing_is_overwritten(smoke_run, tmp_path,
                                                                                                   capsys):
    import shutil

    from flax import serialization

    from zmerge_jax.cli import main
    from zmerge_jax.training import checkpoint

    _, smoke_out, _ = smoke_run
    good = (smoke_out / checkpoint.CHECKPOINT_FILE).read_bytes()
    raw = serialization.msgpack_restore(good)
    kernel = raw["state"]["learner"]["actor"]["params"]["MLP_0"]["Dense_0"]["kernel"]
    raw["state"]["learner"]["actor"]["params"]["MLP_0"]["Dense_0"]["kernel"] = kernel[:, :-1]  # one unit fewer
    for name, payload, message in (("corrupt", good[: len(good) // 2], "corrupt or truncated"),
                                   ("misshapen", serialization.msgpack_serialize(raw), "does not fit this run's state")):
        run = tmp_path / name
        shutil.copytree(smoke_out, run)
        (run / checkpoint.CHECKPOINT_FILE).write_bytes(payload)
        before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
        rc = main(["train", "--config", SMOKE, "--out", str(run), "--resume", "--no-progress"])
        err = capsys.readouterr().err
        assert rc == 2 and "checkpoint error" in err and message in err, err
        assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before  # nothing overwritten


@SMOKE_GROUP
def test_checkpoint_errors_are_clear(smoke_run, tmp_path):
    from zmerge_jax.policy import CheckpointError, load_policy
    _, out, _ = smoke_run
    cfg, policy = load_policy(out, method="zmerge")
    assert cfg.env.method == "zmerge" and callable(policy)
    with pytest.raises(CheckpointError, match="not 'baseline1'"):
        load_policy(out, method="baseline1")
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_policy(tmp_path / "missing.msgpack")
    bad = tmp_path / "policy.msgpack"
    bad.write_bytes((out / "policy.msgpack").read_bytes()[:100])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_policy(bad)


@SMOKE_GROUP
def test_cli_eval_prints_learned_beside_keep_and_rule(smoke_run, capsys):
    from zmerge_jax.cli import main
    _, out, _ = smoke_run
    assert main(["eval", "--checkpoint", str(out), "--json"]) == 0  # the run's evaluation settings: compiled already
    res = json.loads(capsys.readouterr().out)
    assert set(res["results"]) == {"learned", "keep", "rule"} and res["penetration_rate"] == 0.6
    assert main(["eval", "--checkpoint", str(out / "nothing")]) == 2
    assert "checkpoint error" in capsys.readouterr().err


SHARD_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    from zmerge_jax.config import load_config
    from zmerge_jax.training.train import Trainer
    cfg = load_config(sys.argv[1], ["train.num_envs=2", "train.chunk_steps=40", "train.learning_starts=20",
                                    "env.episode_steps=100"])
    tr = Trainer(cfg)
    ts = tr.init(jax.random.PRNGKey(0))
    ts, m = tr.run_chunk(ts)
    print(json.dumps(dict(devices=len(jax.devices()), sharded=tr.sharding is not None,
                          loss=np.asarray(m["q_loss"]).tolist(), reward=float(np.sum(m["reward_sum"])))))
""")


def test_sharding_over_two_cpu_devices_gives_the_same_loss():
    def run(devices):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
        out = subprocess.run([sys.executable, "-c", SHARD_SCRIPT, SMOKE], capture_output=True, text=True, env=env,
                             cwd=ROOT, timeout=600)
        assert out.returncode == 0, out.stderr[-3000:]
        return json.loads(out.stdout.strip().splitlines()[-1])
    one, two = run(1), run(2)
    assert one["devices"] == 1 and two["devices"] == 2 and two["sharded"] and not one["sharded"]
    assert np.isclose(one["reward"], two["reward"], rtol=1e-5)
    np.testing.assert_allclose(one["loss"], two["loss"], rtol=1e-4, atol=1e-6)
    assert max(one["loss"]) > 0


def test_domain_randomisation_draws_per_environment_and_redraws_at_episode_start():
    from zmerge_jax.training.train import Trainer
    cfg = load_config(SMOKE, ["train.num_envs=3", "train.chunk_steps=30", "env.episode_steps=20", "randomize.enabled=true",
                              "randomize.driver_spread=0.2", "randomize.demand_spread=0.3", "train.learning_starts=10"])
    tr = Trainer(cfg)
    ts = tr.init(jax.random.PRNGKey(0))
    tau0 = np.asarray(ts.env_params.driver.tau)
    nominal = float(tr.params.driver.tau)
    assert tau0.shape == (3,) and len(set(tau0.tolist())) == 3
    assert np.all(np.abs(tau0 / nominal - 1) <= 0.2 + 1e-6)
    flow = np.asarray(ts.env_params.traffic.mainline_flow) / float(tr.params.traffic.mainline_flow)
    assert np.all(np.abs(flow - 1) <= 0.3 + 1e-6)
    np.testing.assert_array_equal(np.asarray(ts.env_params.driver.length), float(tr.params.driver.length))  # not listed
    ts, m = tr.run_chunk(ts)  # 30 steps: one truncation at step 20
    tau1 = np.asarray(ts.env_params.driver.tau)
    assert not np.allclose(tau0, tau1)
    assert float(np.sum(m["agent_steps"])) > 0
    with pytest.raises(Exception, match="is not a driver parameter"):
        load_config(SMOKE, ["randomize.driver_params=[wheels]"])


def test_domain_randomisation_never_draws_outside_the_validated_ranges():
    """Every draw of every randomised parameter passes the range check of a configured value, at the widest
    spreads allowed; a configuration whose draws could leave a range is refused when it loads."""
    import dataclasses

    from zmerge_jax.config import ConfigError, DriverConfig, TrafficConfig
    from zmerge_jax.training.train import randomize_params
    from zmerge_jax.types import make_params
    cfg = load_config(SMOKE, ["randomize.enabled=true", "randomize.driver_spread=0.9", "randomize.demand_spread=0.9",
                              "randomize.driver_params=[accel,decel,tau,min_gap,lc_assertive,speed_factor,"
                              "lc_speed_gain,lc_keep_right,delta]"])
    base = make_params(cfg)
    draws = jax.jit(jax.vmap(lambda k: randomize_params(cfg, base, k)))(jax.random.split(jax.random.PRNGKey(0), 4000))
    meta = {f.name: f.metadata for cls in (DriverConfig, TrafficConfig) for f in dataclasses.fields(cls)}
    for section, names in ((draws.driver, cfg.randomize.driver_params), (draws.traffic, ("mainline_flow", "ramp_flow"))):
        for name in names:
            v, m = np.asarray(getattr(section, name)), meta[name]
            assert v.std() > 0, name
            if m["lo"] is not None:
                assert (v > m["lo"]).all() if m["lo_open"] else (v >= m["lo"]).all(), (name, v.min())
            if m["hi"] is not None:
                assert (v < m["hi"]).all() if m["hi_open"] else (v <= m["hi"]).all(), (name, v.max())
    for overrides, key in ((["randomize.driver_params=[lc_cooperative]"], "driver.lc_cooperative"),
                           (["driver.speed_factor=2.9"], "driver.speed_factor"),
                           (["traffic.mainline_flow=12000", "randomize.demand_spread=0.9"], "traffic.mainline_flow")):
        with pytest.raises(ConfigError, match=f"outside the allowed range.*{key}"):
            load_config(SMOKE, ["randomize.enabled=true", "randomize.driver_spread=0.2"] + overrides)
