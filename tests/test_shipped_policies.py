"""Every policy shipped under ``policies/`` (``zmerge ship``) loads as it is, was trained on the observation layout of
the current code and drives the SUMO twin a few steps (real SUMO). When the layout changes, the failure names the
command that retrains the policy and ships it again. A tree without any shipped policy fails.
"""
from __future__ import annotations

import json

import pytest

pytest.importorskip("libsumo", reason="needs the SUMO extra: pip install -e '.[sumo]'")

from tests.conftest import ROOT  # noqa: E402
from zmerge_jax.apps.ship import CARD_FILE, MAX_POLICY_BYTES, SHIPPED, cards, format_readme  # noqa: E402
from zmerge_jax.policy import OBS_LAYOUT, POLICY_FILE, load_policy, read_file  # noqa: E402
from zmerge_jax.v2x import OBS_DIM  # noqa: E402

POLICIES = ROOT / "policies"
FOLDERS = sorted(p for p in POLICIES.iterdir() if p.is_dir()) if POLICIES.is_dir() else []
SUMO_SEED = 1          # development seed (docs/seeds.md)
SUMO_SECONDS = 5.0     # a few SUMO steps: loading and driving are under test, not the policy's quality
SLOTS = ("traffic.max_vehicles=64", "traffic.penetration_rate=0.6")


def test_some_policy_is_shipped():
    assert FOLDERS, (f"no policy under {POLICIES}: train one and ship it with `zmerge ship runs/NAME --name NAME "
                     f"--sumo DIR` (policies/README.md)")


def test_the_card_readme_is_the_one_the_cards_give():
    assert (POLICIES / "README.md").read_text() == format_readme(cards(POLICIES)), \
        "policies/README.md is not written from the cards: run `zmerge ship --card-only`"


@pytest.mark.parametrize("folder", FOLDERS, ids=lambda p: p.name)
def test_shipped_policy_loads_matches_the_observation_and_drives_sumo(folder, tmp_path_factory):
    from sumo_validate.evaluate import EvalSpec, run_seed
    from sumo_validate.settings import SumoSettings

    card = json.loads((folder / CARD_FILE).read_text())
    files = {p.name for p in folder.iterdir()}
    assert files <= {POLICY_FILE, CARD_FILE, *SHIPPED}, f"{folder} ships more than loading needs: {sorted(files)}"
    assert (folder / POLICY_FILE).stat().st_size <= MAX_POLICY_BYTES
    retrain = f"retrain it: `{card['retrain_command']}`, then `{card['ship_command']}`"
    assert (card["obs_layout"], card["obs_dim"]) == (OBS_LAYOUT, OBS_DIM), (
        f"{folder} was trained on observation layout {card['obs_layout']!r} ({card['obs_dim']} numbers); this code "
        f"observes {OBS_LAYOUT!r} ({OBS_DIM}): {retrain}")
    meta, _ = read_file(folder / POLICY_FILE)  # checks format, version and the file's own layout
    assert meta["method"] == card["method"] and meta["step"] == card["step"], f"{folder}/card.json is stale: {retrain}"

    cfg, _ = load_policy(folder)  # what `zmerge eval --checkpoint` and `zmerge sumo-eval --checkpoint` do
    assert cfg.env.method == card["method"]
    spec = EvalSpec(checkpoint=str(folder), policy=None, overrides=SLOTS, duration=SUMO_SECONDS,
                    settings=SumoSettings(cache_dir=str(tmp_path_factory.getbasetemp() / "sumo_cache")))
    summary = run_seed(spec, SUMO_SEED)["summary"]
    assert summary["method"] == card["method"] and summary["steps"] == round(SUMO_SECONDS / cfg.sim.step_length)
    assert summary["agent_steps"] > 0, "no AV was driven by the policy in the SUMO steps"
