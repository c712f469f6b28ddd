"""The policy-transfer study (notebooks/02_policy_transfer.ipynb, docs/sim2sim.md): trained policies scored
in the fast simulator (``training.loop.score_checkpoint``) and in SUMO (``sumo_validate.evaluate.run_seeds``).

``variant_overrides`` gives the training overrides of one variant (method, calibrated surrogate, domain
randomisation); ``transfer_scores`` scores one run folder in every simulator and keeps each score
(``score_cache.ScoreCache``) beside its SUMO runs.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

from zmerge_jax.apps.score_cache import ScoreCache, source_sha256
from zmerge_jax.config import Config
from zmerge_jax.training.loop import score_checkpoint

from sumo_validate.evaluate import EvalSpec, mean_and_std, run_seeds
from sumo_validate.settings import SumoSettings

# Domain randomisation of the transfer study (docs/sim2sim.md): drivers and demand +-20 % per training episode.
# Of the lane-change parameters, those that act on this road (docs/sim2sim.md 4) and can move both ways:
# lc_cooperative defaults to its upper bound 1 (x1.2 is refused by the config's check).
RANDOMIZE_OVERRIDES = ("randomize.enabled=true", "randomize.driver_spread=0.2", "randomize.demand_spread=0.2",
                       "randomize.driver_params=[accel,decel,tau,min_gap,lc_assertive,lc_speed_gain,"
                       "speed_factor]")


def surrogate_overrides(cfg: Config | None) -> tuple:
    """``--set`` overrides that give another config ``cfg``'s ``surrogate`` (None: no surrogate, the plain
    fast simulator)."""
    if cfg is None:
        return ("surrogate.params=[]", "surrogate.scales=[]")
    s = cfg.surrogate
    return (f"surrogate.params=[{','.join(s.params)}]", f"surrogate.scales=[{','.join(repr(float(v)) for v in s.scales)}]")


def variant_overrides(method: str, calibrated: Config | None = None, randomised: bool = False) -> tuple:
    """Training overrides of one transfer variant: the method, the calibrated surrogate, domain randomisation."""
    return ((f"env.method={method}",) + (surrogate_overrides(calibrated) if calibrated is not None else ())
            + (RANDOMIZE_OVERRIDES if randomised else ()))


def transfer_scores(run_dir: str | Path, simulators: dict, sumo_seeds, duration: float, out: Path, episodes: int,
                    workers: int = 2, sumo_overrides: tuple = (), settings: SumoSettings = SumoSettings(),
                    show_progress: bool = False) -> dict:
    """One trained policy from an empty road for ``duration`` s: greedy in each fast simulator of
    ``simulators`` (name -> config overrides, e.g. ``surrogate_overrides``; ``episodes`` roads) and in SUMO
    (``sumo_seeds``). Returns ``{"fast": {name: summary}, "sumo": {"mean", "std"}, "sumo_dir"}``.

    Each score is kept in ``out/transfer.json`` with what it was computed from (the policy file's hash, its
    settings and ``score_cache.source_sha256``, the code's); a later call returns a kept score whose policy,
    settings and code are the same instead of computing it again.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    policy_file = Path(run_dir) / "policy.msgpack"
    policy = hashlib.sha256(policy_file.read_bytes()).hexdigest() if policy_file.is_file() else None
    kept = ScoreCache(out / "transfer.json")

    code = source_sha256()

    def score(name: str, basis: dict, compute):
        return kept.get(name, dict(policy_sha256=policy, code_sha256=code, duration=duration, **basis), compute)

    def fast_score(overrides):
        return score_checkpoint(run_dir, episodes=episodes, overrides=tuple(overrides), references=False,
                                duration=duration)["results"]["learned"]

    def sumo_score():
        spec = EvalSpec(checkpoint=str(run_dir), overrides=tuple(sumo_overrides), duration=duration, settings=settings)
        res = run_seeds(spec, list(sumo_seeds), out, workers=workers, show_progress=show_progress)
        if res["failed"]:
            raise RuntimeError(f"SUMO seeds failed for {run_dir}: {res['failed']} (see {out})")
        return mean_and_std(res)

    fast = {name: score(f"fast:{name}", dict(overrides=list(ov), episodes=episodes), lambda ov=ov: fast_score(ov))
            for name, ov in simulators.items()}
    sumo = score("sumo", dict(seeds=list(sumo_seeds), overrides=list(sumo_overrides)), sumo_score)
    return dict(fast=fast, sumo=sumo, sumo_dir=str(out))
