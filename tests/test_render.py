"""``zmerge render``: every output kind with its frames, the vehicles drawn against the simulator's states,
a 10 s excerpt in the real SUMO beside the fast simulator, and clear errors on bad input."""
from __future__ import annotations

import re

import jax
import numpy as np
import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import DEFAULT_CONFIG  # noqa: E402
from zmerge_jax.apps import render as rd  # noqa: E402
from zmerge_jax.cli import main  # noqa: E402
from zmerge_jax.env import MergeEnv  # noqa: E402
from zmerge_jax.rollout import scan_env_steps  # noqa: E402
from sumo_validate.evaluate import EvalSpec, resolve  # noqa: E402
from sumo_validate.settings import SumoSettings  # noqa: E402

OVERRIDES = ("traffic.max_vehicles=64",)
SEED = 3
EXCERPT_S = 10.0
FPS = 5.0
RECORDED = pytest.mark.xdist_group("render_recorded")  # one worker records the excerpt once (make test: -n 2)


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    return EvalSpec(config=str(DEFAULT_CONFIG), overrides=OVERRIDES, policy="rule", duration=EXCERPT_S,
                    settings=SumoSettings(cache_dir=str(tmp_path_factory.mktemp("sumo_cache"))))


@pytest.fixture(scope="module")
def recorded(spec, tmp_path_factory):
    """A 10 s excerpt of one road in SUMO (the real one, through the twin) and in the fast simulator."""
    req = rd.RenderRequest(out=tmp_path_factory.mktemp("render") / "merge.gif", start_s=0.0, end_s=EXCERPT_S,
                           fps=FPS, seed=SEED, sumo=True, progress=False)
    cfg, recordings = rd.simulate(spec, req)
    return cfg, recordings, req


def expected_steps(cfg, start_s=0.0, end_s=EXCERPT_S, fps=FPS):
    return list(range(int(round(start_s / cfg.sim.step_length)), int(round(end_s / cfg.sim.step_length)),
                      int(round(1 / (fps * cfg.sim.step_length)))))


@RECORDED
def test_sumo_above_the_fast_simulator_on_a_10_s_excerpt(recorded):
    cfg, (sumo, fast), _ = recorded
    steps = int(round(EXCERPT_S / cfg.sim.step_length))
    assert sumo.label.startswith("SUMO 1.") and sumo.label.endswith("(twin)") and fast.label.startswith("fast simulator")
    for rec in (sumo, fast):
        assert rec.num_steps == steps and rec.vehicles["x"].shape == (steps, cfg.traffic.max_vehicles)
        assert rec.vehicles["active"][-1].sum() > 0  # traffic arrived in both
        assert rec.agents[-1].sum() > 0              # and some AVs are agents
    # SUMO's vehicles at each step are those its own step metrics counted after the step before
    assert np.array_equal(sumo.vehicles["active"][1:].sum(axis=1), sumo.series["active"][:-1].astype(int))
    # the two roads are two simulators, not one drawn twice
    assert not np.array_equal(sumo.vehicles["x"], fast.vehicles["x"])


@RECORDED
def test_vehicles_drawn_match_the_states_active_slots(recorded, spec):
    """Each drawn rectangle is an active slot of the state at that step (count and lane), computed again here
    by the project's own rollout (``scan_env_steps``), its colour is its type's, and the actions marked are the
    agents'."""
    cfg, recordings, _ = recorded
    _, fast = recordings
    env, params = MergeEnv.from_config(cfg)
    _, policy = resolve(spec)
    key_reset, key_run = jax.random.split(jax.random.PRNGKey(SEED))
    carry = env.reset(key_reset, params)
    steps = int(round(EXCERPT_S / cfg.sim.step_length))
    _, (_, traj) = jax.jit(lambda c, k: scan_env_steps(env, policy, params, c, k, steps, record=True))(carry, key_run)
    traj = jax.device_get(traj)  # the state after each step = the state drawn at the next
    painter = rd.Painter(cfg, len(recordings))
    checked_frames = 0
    for t in expected_steps(cfg)[1:]:
        img, drawn = painter.frame(recordings, t)
        fast_drawn = drawn[1]
        slots = np.flatnonzero(traj.active[t - 1])
        assert sorted(d.slot for d in fast_drawn) == slots.tolist()
        assert {d.slot: d.lane for d in fast_drawn} == {int(s): int(traj.lane[t - 1][s]) for s in slots}
        # SUMO's panel: one rectangle per active slot of its state
        assert len(drawn[0]) == int(recordings[0].vehicles["active"][t].sum())
        for d in fast_drawn:
            rear = np.mean(d.polygon[:1] + d.polygon[3:], axis=0)
            centre = np.mean(d.polygon, axis=0)
            x, y = (0.6 * rear + 0.4 * centre).round().astype(int)  # inside the body, clear of the action mark
            assert img.getpixel((int(x), int(y))) in rd.SHADES[d.is_av] or d.replaced
            assert (d.action >= 0) == bool(fast.agents[t][d.slot])
        checked_frames += bool(fast_drawn)
    assert checked_frames > 10


@RECORDED
def test_each_output_kind_has_its_frames(recorded, tmp_path):
    from PIL import Image

    cfg, recordings, req = recorded
    n = len(expected_steps(cfg))
    gif = rd.write(cfg, recordings, req, "test")
    with Image.open(req.out) as im:
        assert im.n_frames == n == gif["frames"] and im.size[0] > 1000
    html_req = rd.RenderRequest(**{**req.__dict__, "out": tmp_path / "merge.html"})
    rd.write(cfg, recordings, html_req, "test")
    text = html_req.out.read_text()
    assert text.count('"data:image/png;base64,') == n and "<script" in text and 'type="range"' in text
    assert "http" not in text.split("<script>")[1]  # nothing to fetch: one self-contained file
    times = [float(v) for v in re.search(r"const times = \[(.*?)\];", text).group(1).split(",")]
    assert len(times) == n and times[1] - times[0] == pytest.approx(1 / FPS)
    png_req = rd.RenderRequest(**{**req.__dict__, "out": tmp_path / "still.png", "start_s": 6.0})
    assert rd.write(cfg, recordings, png_req, "test")["frames"] == 1
    painter = rd.Painter(cfg, len(recordings))
    with Image.open(png_req.out) as im:
        assert im.size == (painter.width, painter.height)
    mp4_req = rd.RenderRequest(**{**req.__dict__, "out": tmp_path / "merge.mp4"})
    if rd.find_ffmpeg() is None:
        with pytest.raises(rd.RenderError, match="MP4 needs ffmpeg"):
            rd.write(cfg, recordings, mp4_req, "test")
        return
    rd.write(cfg, recordings, mp4_req, "test")
    import imageio_ffmpeg
    frames, seconds = imageio_ffmpeg.count_frames_and_secs(str(mp4_req.out))
    assert frames == n and seconds == pytest.approx(n / FPS, abs=0.25)


@pytest.mark.parametrize("argv, message", [
    (["--out", "merge.avi"], "unknown output kind '.avi'; allowed: .gif, .mp4, .html, .png"),
    (["--from", "20", "--to", "10"], "--from 20 s must be before --to 10 s"),
    (["--to", "400"], "--to 400 s is beyond the episode (3000 steps x 0.1 s = 300 s"),
    (["--fps", "50"], "--fps 50: allowed (0, 10]"),
    (["--policy", "rule", "--method", "nope"], "env.method"),
])
def test_bad_input_stops_with_a_clear_error(argv, message, capsys, tmp_path):
    out = [] if "--out" in argv else ["--out", str(tmp_path / "x.gif")]
    assert main(["render", "--config", str(DEFAULT_CONFIG), *out, *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.startswith("zmerge render:")
    assert not (tmp_path / "x.gif").exists()


def test_frame_steps_play_in_real_time():
    assert rd.frame_steps(0.1, 0.0, 1.0, 10.0) == range(0, 10, 1)
    assert rd.frame_steps(0.1, 2.0, 4.0, 5.0) == range(20, 40, 2)
    assert len(rd.frame_steps(0.1, 0.0, 60.0, 10.0)) == 600

