"""``zmerge ship``: only what loading needs is copied, the policy loads from the shipped folder, the card's SUMO
figures are the means over the scored seeds, and scores of another policy are refused."""
from __future__ import annotations

import json

import jax
import pytest

from tests.conftest import ROOT
from zmerge_jax.apps.ship import CARD_FILE, ShipError, format_readme, cards, ship
from zmerge_jax.cli import main
from zmerge_jax.config import load_config
from zmerge_jax.policy import POLICY_FILE, load_policy, pair_of


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A run folder written by the trainer's own ``save`` (untrained smoke learner) with a summary.json."""
    from zmerge_jax.training import checkpoint
    from zmerge_jax.training.train import Trainer
    cfg = load_config(ROOT / "configs" / "smoke.yaml", ["train.num_envs=1", "train.eval_envs=1",
                                                         "train.buffer_size=1000", "train.batch_size=8"])
    out = tmp_path_factory.mktemp("runs") / "smoke"
    checkpoint.save(out, cfg, Trainer(cfg).init(jax.random.PRNGKey(0)))
    (out / "summary.json").write_text(json.dumps(dict(stopped_by="total_steps", wall_s=90.0, final_eval={})))
    return out


def sumo_folder(path, checkpoint, seeds_values):
    """A ``zmerge sumo-eval --out`` folder's results.json (its format: sumo_validate.evaluate.write_results)."""
    path.mkdir(parents=True)
    per_seed = [dict(seed=s, penetration_rate=0.6, ramp_success_rate_pct=v, average_speed_mps=20.0)
                for s, v in seeds_values]
    (path / "results.json").write_text(json.dumps(dict(spec=dict(checkpoint=str(checkpoint), duration=600.0),
                                                       per_seed=per_seed)))
    return path


def test_ship_copies_what_loading_needs_and_writes_the_card(run_dir, tmp_path):
    policies = tmp_path / "policies"
    scores = sumo_folder(tmp_path / "sumo", run_dir, [(5001, 90.0), (5002, 96.0)])
    dest = ship(run_dir, "zmerge", policies, (scores,), commit="abc123")
    assert {p.name for p in dest.iterdir()} == {POLICY_FILE, CARD_FILE, "summary.json"}  # no checkpoint
    assert pair_of(dest / POLICY_FILE) == pair_of(run_dir / "checkpoint.msgpack")
    cfg, _ = load_policy(dest)
    assert cfg.env.method == "zmerge"
    card = json.loads((dest / CARD_FILE).read_text())
    assert card["commit"] == "abc123" and card["train_wall_s"] == 90.0
    (cell,) = card["sumo"]
    assert cell["pr"] == 0.6 and cell["seeds"] == [5001, 5002] and cell["duration_s"] == 600.0
    assert cell["metrics"]["ramp_success_rate_pct"]["mean"] == pytest.approx(93.0)
    assert cell["metrics"]["ramp_success_rate_pct"]["std"] == pytest.approx(4.242640687)
    readme = (policies / "README.md").read_text()
    assert readme == format_readme(cards(policies)) and "| 0.6 | 5001-5002 | 600 | 93.0 ± 4.2 |" in readme
    assert card["accel_thresholds"] == [1.47, 2.12] and "AV |a|>2.12 % (past warm-up)" in readme
    other_thresholds = dict(cards(policies)[0], accel_thresholds=[1.3, 2.0])  # the labels are the card's numbers
    assert "AV |a|>2 % (past warm-up)" in format_readme([other_thresholds]) and "2.12" not in format_readme(
        [other_thresholds])

    # scores of the shipped copy are its own; scores of another policy are refused before anything is written
    again = sumo_folder(tmp_path / "sumo_copy", dest, [(5003, 80.0)])
    ship(run_dir, "zmerge", policies, (scores, again), commit="abc123")
    assert json.loads((dest / CARD_FILE).read_text())["sumo"][0]["seeds"] == [5001, 5002, 5003]
    other = sumo_folder(tmp_path / "sumo_other", tmp_path / "elsewhere", [(5001, 50.0)])
    with pytest.raises(ShipError, match="not the policy of"):
        ship(run_dir, "other", policies, (other,))
    assert not (policies / "other").exists()


def test_ship_command_line(run_dir, tmp_path, capsys):
    policies = tmp_path / "policies"
    assert main(["ship", str(run_dir), "--policies", str(policies), "--commit", "abc"]) == 0
    assert (policies / "zmerge" / POLICY_FILE).is_file()  # --name defaults to the method
    assert main(["ship", "--policies", str(policies), "--card-only"]) == 0
    assert main(["ship", str(tmp_path / "missing"), "--policies", str(policies)]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_a_policy_shipped_before_a_default_changed_retrains_in_its_own_world(run_dir, tmp_path):
    """A shipped config.yaml without ``driver.no_pass_right`` (written before the key existed, trained under
    ``follow``) retrains with ``--set driver.no_pass_right=follow``; one that has the key retrains as it is."""
    import yaml

    from zmerge_jax.apps.ship import LEGACY_DEFAULTS, write_readme
    policies = tmp_path / "policies"
    dest = ship(run_dir, "zmerge", policies, commit="abc")
    full = yaml.safe_load((ROOT / "configs" / "default.yaml").read_text())
    assert ("driver", "no_pass_right") in LEGACY_DEFAULTS and "no_pass_right" in full["driver"]
    (dest / "config.yaml").write_text(yaml.safe_dump(full))
    assert " --set " not in cards(policies)[0]["retrain_command"]
    del full["driver"]["no_pass_right"]
    (dest / "config.yaml").write_text(yaml.safe_dump(full))
    (card,) = cards(policies)
    assert card["retrain_command"] == (f"zmerge train --config {dest / 'config.yaml'} --set "
                                       f"driver.no_pass_right=follow --out runs/zmerge")
    assert card["retrain_command"] in write_readme(policies).read_text()
