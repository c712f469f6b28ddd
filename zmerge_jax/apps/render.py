"""``zmerge render``: watch one road, in the fast simulator and (``--sumo``) in SUMO through the twin.

    zmerge render --policy rule --pr 0.6 --seed 1 --from 0 --to 60 --out merge.gif
    zmerge render --checkpoint runs/NAME --sumo --to 30 --out merge.html

A top-down drawing of the segment to scale (``road`` of the config; lane width and the ramp's drawn offset as
SUMO draws the twin's network, ``SumoSettings.lane_width``): the zones (warm-up, pre-merging, merging), the
on-ramp, the acceleration lane with its dead end and the merging point (MP). Vehicles are rectangles of their
length, AVs blue and HVs orange, darker the slower; each agent carries the action it took in that step (the
policy's choice; drawn red with a red outline where the action profiler replaced it by keep). Each road's
header holds its running figures over the steps so far (``metrics.summarize``, the figures ``zmerge eval``
and ``zmerge sumo-eval`` report) and its queue lengths now.

A frame at time t shows the state the policy saw at t (before that step) and the action it chose there. The
fast simulator runs ``MergeEnv.step`` with the policy from an empty road; ``--sumo`` runs the same policy
and seed through ``sumo_validate.evaluate.run_seed`` (what ``zmerge sumo-eval`` scores for that seed), drawn
above. Frames are drawn every ``1 / --fps`` s of simulated time and played in real time.

Outputs by extension: ``.gif`` (Pillow), ``.mp4`` (ffmpeg on PATH, or the one ``imageio-ffmpeg`` ships:
``pip install -e '.[render]'``), ``.html`` (one self-contained file, frames embedded, play/pause and a time
slider) and ``.png`` (one still frame, at ``--from``).
"""
from __future__ import annotations

import base64
import dataclasses
import io
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zmerge_jax.methods import ACCELERATE, GAP, KEEP, LEFT, RIGHT

OUTPUT_KINDS = (".gif", ".mp4", ".html", ".png")
DEFAULT_OUT = "merge.gif"
DEFAULT_SEED = 1           # a development SUMO seed (docs/seeds.md); the fast simulator's PRNG seed too
DEFAULT_FPS = 10.0
DEFAULT_SCALE = 5.0        # px per m
CHUNK_STEPS = 100          # fast-simulator steps per compiled chunk (one compile, a progress bar)
VEHICLE_WIDTH_M = 1.8      # SUMO's default passenger-car width (drawing only)
SHADE_LEVELS = 16          # speed shades per vehicle colour
JAX_CACHE_ENV = "ZMERGE_JAX_CACHE"
CACHE_MIN_COMPILE_S = 1.0  # compiles shorter than this are not cached
FFMPEG_HINT = ("MP4 needs ffmpeg, and none was found: install it (e.g. apt-get install ffmpeg) or the render extra "
               "(pip install -e '.[render]', which ships a binary in imageio-ffmpeg); or write .gif or .html")

# colours (RGB)
PAPER = (250, 250, 247)
INK = (33, 37, 41)
MUTED = (108, 117, 125)
ASPHALT = (88, 92, 99)
MARKING = (240, 240, 240)
DEAD_END = (200, 30, 45)
REPLACED = (230, 20, 40)
ZONE_COLOURS = {"warm-up": (222, 226, 230), "pre-merging zone": (255, 233, 168), "merging zone": (183, 228, 199),
                "exit": (222, 226, 230)}
AV_SLOW, AV_FAST = (8, 48, 107), (158, 202, 245)     # blue: dark = stopped, light = at the speed limit
HV_SLOW, HV_FAST = (127, 39, 4), (253, 196, 140)     # orange

# pixel sizes of the layout
PAD = 16
TOP_BAR = 34
HEADER = 22
ZONE_STRIP = 16
BELOW_ROAD = 22
LEGEND = 30
FONT_SIZE = 13
CLOCK_SIZE = 20


class RenderError(ValueError):
    """Bad input to ``zmerge render``: the message names the flag and what is allowed."""


# --------------------------------------------------------------------------------------------------
# Recording: one road's states, actions and metrics per step
# --------------------------------------------------------------------------------------------------
@dataclass
class Recording:
    """One road from an empty start, per step t = 0..T-1: the state before the step (what the policy saw), the
    policy's action and the profiler's checked kind (-1 for non-agents), and the step's metrics."""

    label: str
    vehicles: dict           # name -> (T, N): the ``VehicleState`` fields x (m), v (m/s), lane, active, is_av
    agents: np.ndarray       # (T, N) bool
    kind: np.ndarray         # (T, N) int32, the policy's discrete action
    accel: np.ndarray        # (T, N) m/s^2, the policy's accelerate parameter
    checked: np.ndarray      # (T, N) int32, after the profiler (-1 for non-agents)
    series: dict             # name -> (T,) ``step_metrics`` of each step (plus the agents' sums)
    step_length: float

    @property
    def num_steps(self) -> int:
        return self.agents.shape[0]


SNAPSHOT_FIELDS = ("x", "v", "lane", "active", "is_av")


def snapshot(state, action, checked) -> dict:
    """The per-slot arrays a frame draws, from an ``EnvState``, the ``HybridAction`` taken on it and the
    profiler's checked kind (``info["checked_kind"]`` of ``MergeEnv.step`` and of the twin)."""
    veh = state.sim.vehicles
    out = {name: getattr(veh, name) for name in SNAPSHOT_FIELDS}
    out.update(agents=state.agents, kind=action.kind, accel=action.accel, checked=checked)
    return out


def _recording(label: str, snaps: dict, series: dict, step_length: float) -> Recording:
    snaps = {k: np.asarray(v) for k, v in snaps.items()}
    return Recording(label=label, vehicles={k: snaps[k] for k in SNAPSHOT_FIELDS}, agents=snaps["agents"],
                     kind=snaps["kind"], accel=snaps["accel"], checked=snaps["checked"],
                     series={k: np.asarray(v) for k, v in series.items()}, step_length=step_length)


def record_fast(cfg, policy, seed: int, num_steps: int, progress: bool = True) -> Recording:
    """``num_steps`` steps of ``MergeEnv`` under ``policy`` from an empty road (PRNG seed ``seed``)."""
    import jax
    from tqdm import tqdm

    from zmerge_jax.env import MergeEnv
    from zmerge_jax.rollout import env_scan_body

    env, params = MergeEnv.from_config(cfg)
    body = env_scan_body(env, policy, params,
                         lambda state, action, info, _: snapshot(state, action, info["checked_kind"]))
    chunk = jax.jit(lambda carry, keys: jax.lax.scan(body, carry, keys))
    key_reset, key_run = jax.random.split(jax.random.PRNGKey(seed))
    carry = env.reset(key_reset, params)
    # the step keys of rollout.scan_env_steps(..., key_run, num_steps), run CHUNK_STEPS at a time (the last
    # chunk padded with keys whose steps are dropped)
    num_chunks = math.ceil(num_steps / CHUNK_STEPS)
    keys = jax.random.split(key_run, num_steps)
    keys = np.concatenate([keys, np.repeat(keys[-1:], num_chunks * CHUNK_STEPS - num_steps, axis=0)])
    parts = []
    with tqdm(total=num_steps, unit="step", desc="fast simulator", disable=not progress, file=sys.stderr) as bar:
        for i in range(num_chunks):
            carry, out = chunk(carry, keys[i * CHUNK_STEPS:(i + 1) * CHUNK_STEPS])
            parts.append(jax.device_get(out))
            bar.update(min(CHUNK_STEPS, num_steps - bar.n))
    series, snaps = jax.tree.map(lambda *a: np.concatenate(a)[:num_steps], *parts)
    return _recording("fast simulator (zmerge_jax)", snaps, series, cfg.sim.step_length)


class _BarQueue:
    """``run_seed``'s progress queue as a tqdm bar."""

    def __init__(self, bar):
        self.bar = bar

    def put(self, item):
        self.bar.update(item[1])


def record_sumo(spec, seed: int, step_length: float, progress: bool = True) -> Recording:
    """``spec`` (its policy, config and duration) in SUMO through the twin with SUMO seed ``seed``:
    ``sumo_validate.evaluate.run_seed``, observed step by step."""
    import jax
    from tqdm import tqdm

    from sumo_validate.evaluate import run_seed
    from sumo_validate.settings import import_sumo

    snaps = []

    def observe(state, action, info):
        snaps.append(jax.device_get(snapshot(state, action, info["checked_kind"])))

    with tqdm(unit="step", desc="SUMO (twin)", disable=not progress, file=sys.stderr) as bar:
        result = run_seed(spec, seed, progress=_BarQueue(bar), observer=observe)
    stacked = {k: np.stack([s[k] for s in snaps]) for k in snaps[0]}
    version = import_sumo()[0].getVersion()[1]
    return _recording(f"{version} (twin)", stacked, result["series"], step_length)


# --------------------------------------------------------------------------------------------------
# Drawing
# --------------------------------------------------------------------------------------------------
def _fonts():
    from matplotlib import font_manager
    from PIL import ImageFont

    def font(size, weight="normal"):
        return ImageFont.truetype(font_manager.findfont(font_manager.FontProperties(family="DejaVu Sans",
                                                                                    weight=weight)), size)
    return dict(text=font(FONT_SIZE), bold=font(FONT_SIZE, "bold"), clock=font(CLOCK_SIZE, "bold"),
                small=font(FONT_SIZE - 2))


def _mix(a, b, w):
    return tuple(int(round(ca + (cb - ca) * w)) for ca, cb in zip(a, b))


SHADES = {True: [_mix(AV_SLOW, AV_FAST, i / (SHADE_LEVELS - 1)) for i in range(SHADE_LEVELS)],
          False: [_mix(HV_SLOW, HV_FAST, i / (SHADE_LEVELS - 1)) for i in range(SHADE_LEVELS)]}


def vehicle_colour(is_av: bool, speed: float, speed_limit: float):
    level = int(round(np.clip(speed / speed_limit, 0.0, 1.0) * (SHADE_LEVELS - 1)))
    return SHADES[bool(is_av)][level]


def _glyph(draw, kind: int, accel: float, cx: float, cy: float, colour, r: float = 3.0):
    """The mark of an action centred at (cx, cy): left/right a triangle up/down (towards the left or the right
    lane), accelerate a triangle forward (backward when braking), gap two bars, keep a dash."""
    if kind == LEFT:
        draw.polygon([(cx - r, cy + r * 0.7), (cx + r, cy + r * 0.7), (cx, cy - r)], fill=colour)
    elif kind == RIGHT:
        draw.polygon([(cx - r, cy - r * 0.7), (cx + r, cy - r * 0.7), (cx, cy + r)], fill=colour)
    elif kind == ACCELERATE:
        s = 1.0 if accel >= 0 else -1.0
        draw.polygon([(cx - s * r * 0.7, cy - r), (cx - s * r * 0.7, cy + r), (cx + s * r, cy)], fill=colour)
    elif kind == GAP:
        draw.rectangle([cx - r, cy - r, cx - r + 1, cy + r], fill=colour)
        draw.rectangle([cx + r - 1, cy - r, cx + r, cy + r], fill=colour)
    elif kind == KEEP:
        draw.rectangle([cx - r, cy - 0.5, cx + r, cy + 0.5], fill=colour)


def _contrast(colour):
    return INK if 0.299 * colour[0] + 0.587 * colour[1] + 0.114 * colour[2] > 140 else MARKING


def _fmt(value, spec, unit=""):
    return "-" if value is None or not np.isfinite(value) else f"{value:{spec}}{unit}"


@dataclass(frozen=True)
class DrawnVehicle:
    slot: int
    lane: int
    is_av: bool
    polygon: tuple   # 4 pixel corners
    action: int      # the drawn action (-1: not an agent)
    replaced: bool   # the profiler replaced it


class Painter:
    """Frames of one or more roads (one panel each, stacked) to scale, ``scale`` px per m."""

    def __init__(self, cfg, num_panels: int, scale: float = DEFAULT_SCALE, title: str = ""):
        from sumo_validate.settings import SumoSettings

        self.road, self.scale, self.title = cfg.road, scale, title
        self.speed_limit = cfg.road.speed_limit
        self.vehicle_length = cfg.driver.length
        self.lane_width = SumoSettings().lane_width
        self.ramp_offset = self.lane_width * cfg.road.mainline_lanes  # as the twin's network draws the ramp
        self.fonts = _fonts()
        w = self.lane_width
        self.y_top_m = cfg.road.mainline_lanes * w + w / 2      # left edge of the leftmost lane
        self.y_bottom_m = -self.ramp_offset - w / 2            # right edge of the ramp at its start
        self.road_px = (self.y_top_m - self.y_bottom_m) * scale
        self.panel_px = HEADER + ZONE_STRIP + self.road_px + BELOW_ROAD
        self.width = int(2 * PAD + cfg.road.length * scale)
        self.width += self.width % 2  # even sizes for MP4 (yuv420p)
        height = int(TOP_BAR + num_panels * self.panel_px + LEGEND)
        self.height = height + height % 2
        self.num_panels = num_panels
        self._background = self._draw_background()

    # geometry ---------------------------------------------------------------------------------------
    def px(self, x_m: float) -> float:
        return PAD + x_m * self.scale

    def road_top(self, panel: int) -> float:
        return TOP_BAR + panel * self.panel_px + HEADER + ZONE_STRIP

    def py(self, panel: int, y_m: float) -> float:
        return self.road_top(panel) + (self.y_top_m - y_m) * self.scale

    def lane_y_m(self, lane: int, x_m: float) -> float:
        """Centre line of ``lane`` at ``x_m`` (m, up = left); lane 0 before the MP is the diagonal ramp."""
        if lane >= 1:
            return lane * self.lane_width
        r = self.road
        return -self.ramp_offset * max((r.merge_start - x_m) / r.ramp_length, 0.0)

    def vehicle_polygon(self, panel: int, lane: int, x_front: float) -> tuple:
        x_rear = x_front - self.vehicle_length
        fx, fy = x_front, self.lane_y_m(lane, x_front)
        rx, ry = x_rear, self.lane_y_m(lane, x_rear)
        ux, uy = fx - rx, fy - ry
        norm = math.hypot(ux, uy) or 1.0
        nx, ny = -uy / norm * VEHICLE_WIDTH_M / 2, ux / norm * VEHICLE_WIDTH_M / 2
        corners = [(rx + nx, ry + ny), (fx + nx, fy + ny), (fx - nx, fy - ny), (rx - nx, ry - ny)]
        return tuple((self.px(x), self.py(panel, y)) for x, y in corners)

    # static layers ----------------------------------------------------------------------------------
    def _zones(self):
        r = self.road
        return [("warm-up", 0.0, r.warmup_end), ("pre-merging zone", r.warmup_end, r.merge_start),
                ("merging zone", r.merge_start, r.accel_lane_end), ("exit", r.accel_lane_end, r.length)]

    def _draw_background(self):
        from PIL import Image, ImageDraw

        img = Image.new("RGB", (self.width, self.height), PAPER)
        draw = ImageDraw.Draw(img)
        for panel in range(self.num_panels):
            self._draw_road(draw, panel)
        self._draw_legend(draw)
        return img

    def _draw_road(self, draw, panel: int):
        r, w, f = self.road, self.lane_width, self.fonts
        top = self.road_top(panel)
        # zones: a labelled strip above the road and their borders across it
        for name, lo, hi in self._zones():
            x0, x1 = self.px(lo), self.px(hi)
            draw.rectangle([x0, top - ZONE_STRIP, x1, top - 2], fill=ZONE_COLOURS[name])
            label = "" if name == "exit" else name
            if label:
                draw.text(((x0 + x1) / 2, top - ZONE_STRIP / 2 - 1), label, font=f["small"], fill=INK, anchor="mm")
        # mainline lanes
        m = r.mainline_lanes
        draw.rectangle([self.px(0), self.py(panel, m * w + w / 2), self.px(r.length), self.py(panel, w / 2)],
                       fill=ASPHALT)
        # acceleration lane (lane 0 from the MP to its dead end) and the diagonal on-ramp
        draw.rectangle([self.px(r.merge_start), self.py(panel, w / 2), self.px(r.accel_lane_end),
                        self.py(panel, -w / 2)], fill=ASPHALT)
        ramp = [(r.ramp_start, -self.ramp_offset + w / 2), (r.merge_start, w / 2), (r.merge_start, -w / 2),
                (r.ramp_start, -self.ramp_offset - w / 2)]
        draw.polygon([(self.px(x), self.py(panel, y)) for x, y in ramp], fill=ASPHALT)
        # markings: dashed lines between lanes (between lane 1 and the acceleration lane too), solid edges
        for lane in range(1, m):
            self._dashed(draw, panel, 0.0, r.length, lane * w + w / 2)
        self._dashed(draw, panel, r.merge_start, r.accel_lane_end, w / 2)
        edge = dict(fill=MARKING, width=1)
        draw.line([self.px(0), self.py(panel, m * w + w / 2) + 1, self.px(r.length), self.py(panel, m * w + w / 2) + 1],
                  **edge)
        draw.line([self.px(0), self.py(panel, w / 2) - 1, self.px(r.merge_start), self.py(panel, w / 2) - 1], **edge)
        draw.line([self.px(r.accel_lane_end), self.py(panel, w / 2) - 1, self.px(r.length),
                   self.py(panel, w / 2) - 1], **edge)
        # zone borders
        for _, lo, _ in self._zones()[1:]:
            draw.line([self.px(lo), top - 2, self.px(lo), top + self.road_px], fill=MUTED, width=1)
        # the dead end: a red-and-white barrier across lane 0
        x_end = self.px(r.accel_lane_end)
        y0, y1 = self.py(panel, w / 2), self.py(panel, -w / 2)
        stripes = 4
        for i in range(stripes):
            ya, yb = y0 + (y1 - y0) * i / stripes, y0 + (y1 - y0) * (i + 1) / stripes
            draw.rectangle([x_end - 3, ya, x_end + 1, yb], fill=DEAD_END if i % 2 == 0 else MARKING)
        draw.text((x_end + 4, y1 + 2), "dead end", font=f["small"], fill=DEAD_END, anchor="la")
        # the merging point and the ramp
        x_mp = self.px(r.merge_start)
        y_below = self.py(panel, -w / 2)
        draw.line([x_mp, top, x_mp, y_below + 6], fill=INK, width=2)
        draw.text((x_mp + 3, y_below + 2), "MP", font=f["bold"], fill=INK, anchor="la")
        draw.text((self.px(r.ramp_start) - 4, self.py(panel, -self.ramp_offset)), "on-ramp", font=f["small"],
                  fill=MUTED, anchor="rm")
        draw.text((self.px((r.merge_start + r.accel_lane_end) / 2), y_below + 2), "acceleration lane",
                  font=f["small"], fill=MUTED, anchor="ma")
        # scale: a tick every 50 m
        y_ticks = top + self.road_px + 2
        for x in np.arange(0.0, r.length + 1e-6, 50.0):
            draw.line([self.px(x), y_ticks, self.px(x), y_ticks + 4], fill=MUTED)
            draw.text((self.px(x), y_ticks + 5), f"{x:.0f} m", font=f["small"], fill=MUTED, anchor="ma")

    def _dashed(self, draw, panel, x0, x1, y_m, dash=3.0, gap=6.0):
        y = self.py(panel, y_m)
        x = x0
        while x < x1:
            draw.line([self.px(x), y, self.px(min(x + dash, x1)), y], fill=MARKING, width=1)
            x += dash + gap

    def _draw_legend(self, draw):
        f = self.fonts
        y = self.height - LEGEND / 2
        x = PAD
        for label, is_av in (("AV", True), ("HV", False)):
            draw.text((x, y), label, font=f["bold"], fill=INK, anchor="lm")
            x += 26
            for colour in SHADES[is_av]:
                draw.rectangle([x, y - 5, x + 6, y + 5], fill=colour)
                x += 6
            x += 12
        draw.text((x, y), f"speed 0 to {self.speed_limit:.0f} m/s (darker = slower)", font=f["small"], fill=MUTED,
                  anchor="lm")
        x += 250
        draw.text((x, y), "AV action:", font=f["bold"], fill=INK, anchor="lm")
        x += 78
        for kind, label in ((LEFT, "left"), (RIGHT, "right"), (ACCELERATE, "accelerate"), (ACCELERATE, "brake"),
                            (GAP, "gap"), (KEEP, "keep")):
            draw.rectangle([x, y - 6, x + 16, y + 6], fill=AV_SLOW)
            _glyph(draw, kind, -1.0 if label == "brake" else 1.0, x + 8, y, MARKING)
            draw.text((x + 20, y), label, font=f["small"], fill=INK, anchor="lm")
            x += 28 + draw.textlength(label, font=f["small"])
        draw.rectangle([x, y - 6, x + 16, y + 6], fill=AV_FAST, outline=REPLACED, width=2)
        _glyph(draw, LEFT, 0.0, x + 8, y, REPLACED)
        draw.text((x + 20, y), "red: replaced by the profiler (keep)", font=f["small"], fill=INK, anchor="lm")

    # frames -----------------------------------------------------------------------------------------
    def frame(self, recordings: list, t: int, header: str = ""):
        """The image of step ``t`` of each recording (one panel each) and the vehicles drawn, per panel."""
        from PIL import ImageDraw

        img = self._background.copy()
        draw = ImageDraw.Draw(img)
        f = self.fonts
        dt = recordings[0].step_length
        draw.text((PAD, TOP_BAR / 2), f"t = {t * dt:.1f} s", font=f["clock"], fill=INK, anchor="lm")
        draw.text((PAD + 150, TOP_BAR / 2), header, font=f["text"], fill=MUTED, anchor="lm")
        drawn = [self._draw_panel(draw, panel, rec, t) for panel, rec in enumerate(recordings)]
        return img, drawn

    def _draw_panel(self, draw, panel: int, rec: Recording, t: int) -> list:
        from zmerge_jax.metrics import summarize

        f = self.fonts
        veh = {k: v[t] for k, v in rec.vehicles.items()}
        agents, kind, accel, checked = rec.agents[t], rec.kind[t], rec.accel[t], rec.checked[t]
        drawn = []
        for slot in np.flatnonzero(veh["active"]):
            lane, is_av = int(veh["lane"][slot]), bool(veh["is_av"][slot])
            colour = vehicle_colour(is_av, float(veh["v"][slot]), self.speed_limit)
            poly = self.vehicle_polygon(panel, lane, float(veh["x"][slot]))
            replaced = bool(agents[slot]) and int(kind[slot]) != int(checked[slot])
            draw.polygon(poly, fill=colour, outline=REPLACED if replaced else None, width=2 if replaced else 1)
            action = int(kind[slot]) if agents[slot] else -1
            if action >= 0:
                cx, cy = sum(p[0] for p in poly) / 4, sum(p[1] for p in poly) / 4
                _glyph(draw, action, float(accel[slot]), cx, cy, REPLACED if replaced else _contrast(colour))
            drawn.append(DrawnVehicle(int(slot), lane, is_av, poly, action, replaced))
        # header: the road's label, vehicles now, running figures over the steps so far, queues now
        y = TOP_BAR + panel * self.panel_px + HEADER / 2
        draw.text((PAD, y), rec.label, font=f["bold"], fill=INK, anchor="lm")
        n_av = int(np.sum(veh["active"] & veh["is_av"]))
        if t > 0:
            s = summarize({k: v[:t] for k, v in rec.series.items()}, 1, t, rec.step_length)
            success = (f"{_fmt(s['ramp_success_rate_pct'], '.0f', ' %')} of {s['ramp_resolved']:.0f}")
            speed = _fmt(s["average_speed_mps"], ".1f", " m/s")
            queues = tuple(int(rec.series[k][t - 1]) for k in ("queue_accel", "queue_premerge", "queue_ramp"))
        else:
            success, speed, queues = "-", "-", (0, 0, 0)
        text = (f"vehicles {len(drawn)} (AVs {n_av}, agents {int(np.sum(agents))})    ramp success {success}    "
                f"average speed {speed}    queues: acceleration lane {queues[0]}, pre-merging {queues[1]}, "
                f"on-ramp {queues[2]}")
        draw.text((PAD + draw.textlength(rec.label, font=f["bold"]) + 24, y), text, font=f["text"], fill=INK,
                  anchor="lm")
        return drawn


# --------------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------------
def find_ffmpeg() -> str | None:
    """ffmpeg on PATH, else the binary of ``imageio-ffmpeg`` if installed, else None."""
    path = shutil.which("ffmpeg")
    if path:
        return path
    try:
        import imageio_ffmpeg
    except ImportError:
        return None
    try:
        return imageio_ffmpeg.get_ffmpeg_exe()
    except RuntimeError:
        return None


def _palette(painter: Painter):
    """One 256-colour palette for every GIF frame: the background and every vehicle shade and mark."""
    from PIL import Image, ImageDraw

    sample = painter._background.copy()
    draw = ImageDraw.Draw(sample)
    colours = SHADES[True] + SHADES[False] + [REPLACED, MARKING, INK]
    for i, colour in enumerate(colours):
        draw.rectangle([i * 8, 0, i * 8 + 7, 7], fill=colour)
    return sample.quantize(colors=256, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)


class GifWriter:
    def __init__(self, path: Path, fps: float, painter: Painter):
        from PIL import Image

        self.path, self.frames, self.duration_ms = path, [], 1000.0 / fps
        self.palette, self.dither = _palette(painter), Image.Dither.NONE

    def add(self, img):
        self.frames.append(img.quantize(palette=self.palette, dither=self.dither))

    def close(self):
        first, *rest = self.frames
        first.save(self.path, save_all=True, append_images=rest, duration=self.duration_ms, loop=0, optimize=False,
                   disposal=1)


class PngWriter:
    def __init__(self, path: Path, fps: float, painter: Painter):
        self.path, self.saved = path, False

    def add(self, img):
        if not self.saved:
            img.save(self.path, optimize=True)
            self.saved = True

    def close(self):
        pass


class Mp4Writer:
    """Raw RGB frames piped to ffmpeg (H.264, yuv420p: plays in browsers and players)."""

    def __init__(self, path: Path, fps: float, painter: Painter):
        ffmpeg = find_ffmpeg()
        if ffmpeg is None:
            raise RenderError(FFMPEG_HINT)
        cmd = [ffmpeg, "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s",
               f"{painter.width}x{painter.height}", "-r", f"{fps:g}", "-i", "-", "-c:v", "libx264", "-pix_fmt",
               "yuv420p", "-preset", "veryfast", "-crf", "20", str(path)]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE)

    def add(self, img):
        self.proc.stdin.write(img.tobytes())

    def close(self):
        _, err = self.proc.communicate()
        if self.proc.returncode != 0:
            raise RenderError(f"ffmpeg failed (exit code {self.proc.returncode}): {err.decode(errors='replace').strip()}")


HTML_HEAD = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{title}</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 16px; background: #fafaf7; color: #212529; }}
#frame {{ max-width: 100%; image-rendering: auto; border: 1px solid #dee2e6; }}
.bar {{ display: flex; gap: 12px; align-items: center; margin: 8px 0; }}
#slider {{ flex: 1; }}
button {{ font-size: 15px; min-width: 80px; }}
</style></head><body>
<h3>{title}</h3>
<img id="frame" alt="frame">
<div class="bar"><button id="play">Pause</button><input id="slider" type="range" min="0" value="0">
<span id="clock"></span></div>
<p>Space: play/pause; left/right arrow: one frame back/forward.</p>
<script>
const frames = [
"""

HTML_TAIL = """];
const times = {times};
const fps = {fps};
const img = document.getElementById("frame"), slider = document.getElementById("slider"),
      button = document.getElementById("play"), clock = document.getElementById("clock");
slider.max = frames.length - 1;
let i = 0, playing = true, timer = null;
function show(k) {{ i = (k + frames.length) % frames.length; img.src = frames[i]; slider.value = i;
  clock.textContent = "t = " + times[i].toFixed(1) + " s (frame " + (i + 1) + " of " + frames.length + ")"; }}
function play(on) {{ playing = on; button.textContent = on ? "Pause" : "Play"; clearInterval(timer);
  if (on) timer = setInterval(() => show(i + 1), 1000 / fps); }}
button.onclick = () => play(!playing);
slider.oninput = () => {{ play(false); show(parseInt(slider.value)); }};
document.onkeydown = (e) => {{ if (e.key === " ") {{ play(!playing); e.preventDefault(); }}
  else if (e.key === "ArrowRight") {{ play(false); show(i + 1); }} else if (e.key === "ArrowLeft") {{ play(false); show(i - 1); }} }};
show(0); play(true);
</script></body></html>
"""


class HtmlWriter:
    """One self-contained HTML file: every frame a palette PNG in a data URL, streamed to the file."""

    def __init__(self, path: Path, fps: float, painter: Painter, times=(), title: str = "zmerge render"):
        self.path, self.fps, self.times = path, fps, list(times)
        self.palette = _palette(painter)
        self.tmp = path.with_name(path.name + ".tmp")
        self.file = self.tmp.open("w")
        self.file.write(HTML_HEAD.format(title=title))

    def add(self, img):
        from PIL import Image

        buf = io.BytesIO()
        img.quantize(palette=self.palette, dither=Image.Dither.NONE).save(buf, format="PNG")
        self.file.write('"data:image/png;base64,' + base64.b64encode(buf.getvalue()).decode() + '",\n')

    def close(self):
        self.file.write(HTML_TAIL.format(times=[round(t, 3) for t in self.times], fps=f"{self.fps:g}"))
        self.file.close()
        self.tmp.replace(self.path)


WRITERS = {".gif": GifWriter, ".mp4": Mp4Writer, ".html": HtmlWriter, ".png": PngWriter}


# --------------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RenderRequest:
    out: Path
    start_s: float = 0.0
    end_s: float = 60.0
    fps: float = DEFAULT_FPS
    seed: int = DEFAULT_SEED
    sumo: bool = False
    scale: float = DEFAULT_SCALE
    progress: bool = True


def frame_steps(step_length: float, start_s: float, end_s: float, fps: float) -> range:
    """The steps drawn: every ``1 / (fps dt)`` steps from ``start_s`` up to (not including) ``end_s``."""
    stride = max(1, int(round(1.0 / (fps * step_length))))
    return range(int(round(start_s / step_length)), int(round(end_s / step_length)), stride)


def check_output(out: Path) -> None:
    if out.suffix.lower() not in OUTPUT_KINDS:
        raise RenderError(f"--out {out}: unknown output kind {out.suffix or '(no extension)'!r}; allowed: "
                          f"{', '.join(OUTPUT_KINDS)}")
    if out.suffix.lower() == ".mp4" and find_ffmpeg() is None:
        raise RenderError(FFMPEG_HINT)


def check_request(req: RenderRequest, cfg) -> None:
    """Every bad input, before any work, with the flag named and what is allowed."""
    dt = cfg.sim.step_length
    episode_s = cfg.env.episode_steps * dt
    check_output(req.out)
    if req.start_s < 0:
        raise RenderError(f"--from {req.start_s:g} s: must be >= 0")
    if not req.start_s < req.end_s:
        raise RenderError(f"--from {req.start_s:g} s must be before --to {req.end_s:g} s")
    if req.end_s > episode_s + 1e-9:
        raise RenderError(f"--to {req.end_s:g} s is beyond the episode ({cfg.env.episode_steps} steps x "
                          f"{dt:g} s = {episode_s:g} s; allowed: --to <= {episode_s:g}, or raise env.episode_steps "
                          f"with --set)")
    if not 0 < req.fps <= 1.0 / dt + 1e-9:
        raise RenderError(f"--fps {req.fps:g}: allowed (0, {1.0 / dt:g}] (at most one frame per step of "
                          f"sim.step_length = {dt:g} s)")
    if not req.scale > 0:
        raise RenderError(f"--scale {req.scale:g}: must be > 0 px per m")
    if req.seed < 0:
        raise RenderError(f"--seed {req.seed}: must be >= 0")
    if req.sumo:
        from sumo_validate.settings import import_sumo
        import_sumo()


def simulate(spec, req: RenderRequest):
    """``(cfg, recordings)``: the fast simulator's road (and, with ``req.sumo``, SUMO's, first) up to ``req.end_s``.

    ``spec`` is a ``sumo_validate.evaluate.EvalSpec`` (config, overrides, policy or checkpoint): the fast
    simulator and the twin use its resolved config and policy. Bad input stops before any work.
    """
    from sumo_validate.evaluate import resolve

    check_output(req.out)
    cfg, policy = resolve(spec)
    check_request(req, cfg)
    dt = cfg.sim.step_length
    num_steps = frame_steps(dt, req.start_s, req.end_s, req.fps).stop
    recordings = [record_fast(cfg, policy, req.seed, num_steps, req.progress)]
    if req.sumo:
        twin_spec = dataclasses.replace(spec, duration=num_steps * dt)
        recordings.insert(0, record_sumo(twin_spec, req.seed, dt, req.progress))
    return cfg, recordings


def describe(spec, cfg, seed: int) -> str:
    policy = f"checkpoint {spec.checkpoint}" if spec.checkpoint else f"{spec.policy} policy"
    return f"{policy}  |  method {cfg.env.method}  |  PR {cfg.traffic.penetration_rate:g}  |  seed {seed}  |  real time"


def write(cfg, recordings: list, req: RenderRequest, header: str = "") -> dict:
    """Draw the frames of ``req`` from ``recordings`` into ``req.out``; returns what was written."""
    from tqdm import tqdm

    dt = cfg.sim.step_length
    steps = frame_steps(dt, req.start_s, req.end_s, req.fps)
    painter = Painter(cfg, len(recordings), req.scale)
    kind = req.out.suffix.lower()
    req.out.parent.mkdir(parents=True, exist_ok=True)
    fps = 1.0 / (steps.step * dt)  # real time
    extra = dict(times=[t * dt for t in steps], title=f"zmerge render: {header}") if kind == ".html" else {}
    writer = WRITERS[kind](req.out, fps, painter, **extra)
    frames = [steps[0]] if kind == ".png" else steps
    for t in tqdm(frames, unit="frame", desc=f"draw {req.out.name}", disable=not req.progress, file=sys.stderr):
        writer.add(painter.frame(recordings, t, header)[0])
    writer.close()
    return dict(out=str(req.out), frames=len(frames), fps=fps, start_s=steps[0] * dt, end_s=req.end_s,
                roads=[r.label for r in recordings], size_bytes=req.out.stat().st_size)


def render(spec, req: RenderRequest) -> dict:
    """``simulate`` then ``write``; returns what was written and how long each part took."""
    t0 = time.perf_counter()
    cfg, recordings = simulate(spec, req)
    t1 = time.perf_counter()
    out = write(cfg, recordings, req, describe(spec, cfg, req.seed))
    t2 = time.perf_counter()
    return dict(out, simulate_s=t1 - t0, draw_and_write_s=t2 - t1, wall_s=t2 - t0)


def add_parser(subparsers):
    """Add ``render`` to ``zmerge``'s subcommands; the parsed namespace carries ``func=main``."""
    import argparse

    p = subparsers.add_parser("render", help="an animation of one road (fast simulator; --sumo: SUMO above it)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--checkpoint", default=None, metavar="PATH", help="a trained policy (runs/NAME)")
    which.add_argument("--policy", choices=("keep", "rule", "random"), default=None,
                       help="a reference policy (default: rule when no --checkpoint)")
    p.add_argument("--config", default=None, help="YAML config for a reference policy (default: configs/default.yaml)")
    p.add_argument("--method", default=None, help="env.method (zmerge, baseline1..3, hv; default: the config's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key (repeatable)")
    p.add_argument("--pr", type=float, default=None, help="penetration rate (default: the config's)")
    p.add_argument("--seed", type=int, default=DEFAULT_SEED,
                   help="SUMO seed and fast-simulator PRNG seed (default: %(default)s)")
    p.add_argument("--from", dest="start", type=float, default=0.0, help="first frame, s (default: %(default)s)")
    p.add_argument("--to", dest="end", type=float, default=60.0, help="end of the excerpt, s (default: %(default)s)")
    p.add_argument("--fps", type=float, default=DEFAULT_FPS,
                   help="frames per simulated second, played in real time (default: %(default)s)")
    p.add_argument("--sumo", action="store_true", help="also run SUMO through the twin, drawn above")
    p.add_argument("--out", type=Path, default=Path(DEFAULT_OUT),
                   help=f"output: {', '.join(OUTPUT_KINDS)} (default: %(default)s)")
    p.add_argument("--scale", type=float, default=DEFAULT_SCALE, help="px per m (default: %(default)s)")
    p.add_argument("--cache-dir", default=None, help="where built SUMO scenarios are kept "
                                                     "(default: $ZMERGE_SUMO_CACHE or ~/.cache/zmerge/sumo)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=main)
    return p


def use_compilation_cache() -> Path:
    """JAX's persistent compilation cache in ``$ZMERGE_JAX_CACHE`` (default ``~/.cache/zmerge/jax``): a second
    render of the same config and policy skips most of the compile, which is most of a short render."""
    import jax

    path = Path(os.environ.get(JAX_CACHE_ENV) or Path.home() / ".cache" / "zmerge" / "jax")
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", CACHE_MIN_COMPILE_S)
    return path


def main(args) -> int:
    from zmerge_jax.config import ConfigError

    from sumo_validate.evaluate import EvalError, EvalSpec
    from sumo_validate.network import NetworkError
    from sumo_validate.settings import SettingsError, SumoNotAvailable, SumoSettings

    try:
        if args.checkpoint and args.config:
            raise RenderError("--config is for reference policies; a checkpoint carries its own config "
                              "(change settings with --set)")
        overrides = (tuple(args.overrides) + ((f"env.method={args.method}",) if args.method else ())
                     + ((f"traffic.penetration_rate={args.pr}",) if args.pr is not None else ()))
        spec = EvalSpec(config=None if args.checkpoint else (args.config or "configs/default.yaml"),
                        overrides=overrides, policy=None if args.checkpoint else (args.policy or "rule"),
                        checkpoint=args.checkpoint, duration=args.end,
                        settings=SumoSettings(cache_dir=args.cache_dir) if args.cache_dir else SumoSettings())
        req = RenderRequest(out=args.out, start_s=args.start, end_s=args.end, fps=args.fps, seed=args.seed,
                            sumo=args.sumo, scale=args.scale, progress=not args.no_progress)
        use_compilation_cache()
        out = render(spec, req)
    except (RenderError, ConfigError, EvalError, NetworkError, SettingsError, SumoNotAvailable) as err:
        print(f"zmerge render: {err}", file=sys.stderr)
        return 2
    print(f"wrote {out['out']}: {out['frames']} frame(s) from {out['start_s']:.1f} to {out['end_s']:.1f} s at "
          f"{out['fps']:g} fps (real time), {out['size_bytes'] / 1e6:.1f} MB; roads: {', '.join(out['roads'])}; "
          f"{out['wall_s']:.1f} s (simulate {out['simulate_s']:.1f} s, draw and write {out['draw_and_write_s']:.1f} s)")
    return 0


__all__ = ["Recording", "Painter", "RenderError", "RenderRequest", "render", "simulate", "write", "record_fast",
           "record_sumo", "frame_steps", "snapshot"]
