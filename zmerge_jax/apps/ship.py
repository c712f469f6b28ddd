"""``zmerge ship``: copy a trained run folder into ``policies/NAME`` with only what loading needs, and write the card.

    zmerge ship RUN_DIR --name zmerge [--sumo DIR ...] [--policies policies] [--command "..."] [--commit SHA]
    zmerge ship --card-only [--policies policies]       # rewrite policies/README.md from the cards

A shipped policy is a folder that ``zmerge eval --checkpoint policies/NAME`` and ``zmerge sumo-eval
--checkpoint policies/NAME`` load as it is (``zmerge_jax.policy.load_policy`` reads a folder without a
checkpoint from its ``policy.msgpack``):

- ``policy.msgpack``: the networks, the observation layout and the whole configuration (``zmerge_jax.policy``);
  when the run's ``policy.msgpack`` does not belong to its ``checkpoint.msgpack`` (a stop between the two
  writes), the networks are taken from the checkpoint, as loading the run folder would. The checkpoint itself
  (optimisers, replay buffer, environments: many MB) is not shipped;
- ``config.yaml``: the same configuration as YAML; ``zmerge train --config policies/NAME/config.yaml`` retrains it;
- ``eval.csv``, ``summary.json``: the learning curve's evaluations and the run's summary (fast simulator);
- ``card.json``: what ``policies/README.md`` is written from: method, observation layout, steps, training
  command and wall-clock time, the commit, and the SUMO scores per penetration rate with their seeds.

The SUMO scores are read from ``--sumo`` folders: ``zmerge sumo-eval --checkpoint RUN_DIR --out DIR`` folders
(their ``results.json``, which must name this run as its checkpoint) or ``zmerge reproduce`` output folders
(every finished SUMO unit of this run's method and training seed). A run folder inside a ``zmerge reproduce``
output (``OUT/units/train/NAME``) is scored from that output without ``--sumo``.
"""
from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

CARD_FILE = "card.json"
CARD_VERSION = 1
README = "README.md"
SHIPPED = ("config.yaml", "eval.csv", "summary.json")  # copied beside policy.msgpack when the run has them
MAX_POLICY_BYTES = 1_000_000  # a shipped policy.msgpack above this is refused (the networks of fast.yaml: ~0.2 MB)
# SUMO figures on the card: (summary key, column label, format); {comfort}/{acceptable} are the card's
# metrics.comfort_accel / acceptable_accel (metrics.accel_labels)
CARD_METRICS = (
    ("ramp_success_rate_pct", "ramp success %", "{:.1f}"),
    ("average_speed_mps", "speed m/s", "{:.2f}"),
    ("av_collision_rate_pct", "AV coll. %", "{:.2f}"),
    ("av_past_warmup_share_above_acceptable_pct", "AV |a|>{acceptable} % (past warm-up)", "{:.1f}"),
    ("av_past_warmup_mean_abs_jerk_mps3", "AV jerk m/s^3 (past warm-up)", "{:.2f}"),
    ("share_above_acceptable_pct", "all |a|>{acceptable} %", "{:.1f}"),
    ("mean_abs_jerk_mps3", "all jerk m/s^3", "{:.2f}"),
    ("invalid_action_share_pct", "replaced by profiler %", "{:.1f}"),
)


# Settings whose default changed after policies were shipped: a run's config.yaml written before the key existed
# was trained under the value given here, which retraining it must set (driver.no_pass_right: follow until
# 2026-12-20, when SUMO's form lc2013 became the default; docs/sim2sim.md 6.8)
LEGACY_DEFAULTS = {("driver", "no_pass_right"): "follow"}


class ShipError(ValueError):
    """A run folder or score folder that cannot be shipped; the message says what is wrong."""


def _git_commit(where: Path) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(where), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ShipError(f"cannot read {path}: {err}") from None


def _reproduce_root(run_dir: Path) -> Path | None:
    """The ``zmerge reproduce`` output a run folder belongs to (``OUT/units/train/NAME``), if any."""
    root = run_dir.parent.parent.parent
    if run_dir.parent.name == "train" and run_dir.parent.parent.name == "units" and (root / "results.json").is_file():
        return root
    return None


def _same(a, b) -> bool:
    return Path(a).resolve() == Path(b).resolve()


def _same_policy(path, run_dir: Path, pair: str | None) -> bool:
    """Whether ``path`` (a scored checkpoint) is ``run_dir`` or a copy of its policy (the same save's ``pair``)."""
    from zmerge_jax.policy import pair_of, policy_file

    path = Path(path)
    if _same(path, run_dir):
        return True
    if pair is None or not path.exists():
        return False
    return pair_of(policy_file(path) if path.is_dir() else path) == pair


def legacy_overrides(config_yaml: Path) -> list[str]:
    """``KEY=VALUE`` for each ``LEGACY_DEFAULTS`` key that ``config_yaml`` (a run's whole configuration) lacks."""
    import yaml

    try:
        data = yaml.safe_load(Path(config_yaml).read_text()) or {}
    except (OSError, yaml.YAMLError):
        return []
    return [f"{section}.{key}={value}" for (section, key), value in LEGACY_DEFAULTS.items()
            if key not in (data.get(section) or {})]


def retrain_command(dest: Path, name: str, command: str | None = None) -> str:
    """The command that retrains the policy shipped in ``dest`` in the world it was trained in: ``command`` (a
    card's, ``zmerge train --config C --out runs/NAME``; default: the one for ``dest``) with a ``--set`` for each
    ``legacy_overrides`` of the folder's config.yaml that it lacks."""
    command = command or f"zmerge train --config {dest / 'config.yaml'} --out runs/{name}"
    sets = "".join(f" --set {o}" for o in legacy_overrides(dest / "config.yaml") if f"--set {o}" not in command)
    return command.replace(" --out ", f"{sets} --out ", 1)


def sumo_rows(run_dir: Path, folder: Path, method: str, pair: str | None) -> tuple[list[dict], str | None]:
    """(one row per SUMO seed: {pr, seed, duration, summary}, the training command if the folder says it); a
    sumo-eval folder must have scored ``run_dir`` or a copy of its policy (``pair``: the policy's save token)."""
    results = _read_json(folder / "results.json")
    if "units" in results:  # zmerge reproduce
        train = [u for u in results["units"] if u["kind"] == "train" and _same(u["dir"], run_dir)]
        if not train:
            raise ShipError(f"{folder} (zmerge reproduce) has no training unit in {run_dir}")
        seed = train[0]["train_seed"]
        plan = results.get("plan", {})
        rows = [dict(pr=u["pr"], seed=u["sumo_seed"], duration=plan.get("duration"), summary=u["result"])
                for u in results["units"] if u["kind"] == "sumo" and u["label"] == method
                and u["train_seed"] == seed and u["status"] in ("done", "cached")]
        command = (f"zmerge reproduce --out {folder} (training unit {train[0]['name']}: --train-config "
                   f"{plan.get('train_config')} --train-pr {plan.get('train_pr')} --train-steps "
                   f"{plan.get('train_steps')} --train-minutes {plan.get('train_minutes')})")
        return rows, command
    spec = results.get("spec", {})
    if not spec.get("checkpoint") or not _same_policy(spec["checkpoint"], run_dir, pair):
        raise ShipError(f"{folder}/results.json scored {spec.get('checkpoint')!r}, not the policy of {run_dir}")
    return [dict(pr=s["penetration_rate"], seed=s["seed"], duration=spec.get("duration"), summary=s)
            for s in results.get("per_seed", [])], None


def score_table(rows: list[dict]) -> list[dict]:
    """Per penetration rate: the seeds, the duration and the mean and std (ddof 1) over seeds of CARD_METRICS."""
    out = []
    for pr in sorted({float(r["pr"]) for r in rows}):
        at = sorted((r for r in rows if float(r["pr"]) == pr), key=lambda r: r["seed"])
        cell = dict(pr=pr, seeds=[int(r["seed"]) for r in at], duration_s=at[0]["duration"], metrics={})
        for key, _, _ in CARD_METRICS:
            v = np.asarray([r["summary"].get(key, math.nan) for r in at], np.float64)
            v = v[np.isfinite(v)]
            if v.size:
                cell["metrics"][key] = dict(mean=float(v.mean()), std=float(v.std(ddof=1)) if v.size > 1 else 0.0)
        out.append(cell)
    return out


def ship(run_dir: str | Path, name: str, policies: str | Path = "policies", sumo: tuple = (),
         command: str | None = None, commit: str | None = None) -> Path:
    """Copy ``run_dir``'s policy into ``policies/name`` (module docstring), write its card and the README."""
    from zmerge_jax.metrics import accel_thresholds
    from zmerge_jax.policy import CheckpointError, POLICY_FILE, policy_file, read_config, read_file, save_policy

    run_dir, dest = Path(run_dir), Path(policies) / name
    if not name or "/" in name or name.startswith("."):
        raise ShipError(f"--name must be a plain folder name, got {name!r}")
    source = policy_file(run_dir)
    try:
        meta, state = read_file(source)
    except CheckpointError as err:
        raise ShipError(str(err)) from None
    cfg = read_config(meta, source)
    folders = [Path(f) for f in sumo]
    root = _reproduce_root(run_dir)
    if root is not None and not any(_same(f, root) for f in folders):
        folders.append(root)
    rows, inferred = [], None
    for folder in folders:
        r, c = sumo_rows(run_dir, folder, cfg.env.method, meta.get("pair"))
        rows += r
        inferred = inferred or c
    dest.mkdir(parents=True, exist_ok=True)
    for f in (POLICY_FILE, CARD_FILE, *SHIPPED):  # nothing of an earlier shipment stays behind
        (dest / f).unlink(missing_ok=True)
    if meta.get("kind") == "train_state":  # the networks of the checkpoint (module docstring)
        save_policy(dest, cfg, state["learner"]["actor"], state["learner"]["q"], meta["step"], meta.get("pair"))
    else:
        shutil.copyfile(source, dest / POLICY_FILE)
    size = (dest / POLICY_FILE).stat().st_size
    if size > MAX_POLICY_BYTES:
        raise ShipError(f"{dest / POLICY_FILE} is {size / 1e6:.1f} MB, above {MAX_POLICY_BYTES / 1e6:.1f} MB")
    for f in SHIPPED:
        if (run_dir / f).is_file():
            shutil.copyfile(run_dir / f, dest / f)
    summary = _read_json(run_dir / "summary.json") if (run_dir / "summary.json").is_file() else {}

    card = dict(
        version=CARD_VERSION, name=name, method=cfg.env.method, obs_layout=meta["obs_layout"], obs_dim=meta["obs_dim"],
        step=int(meta["step"]), total_steps=cfg.train.total_steps, stopped_by=summary.get("stopped_by"),
        train_wall_s=summary.get("wall_s"), source=str(run_dir),
        commit=commit or _git_commit(Path.cwd()), commit_of="--commit" if commit else "HEAD when shipped",
        train_command=command or inferred,
        retrain_command=retrain_command(dest, name),
        ship_command=(f"zmerge sumo-eval --checkpoint runs/{name} --seeds 3 --first-seed 5001 --duration 600 --out "
                      f"results/{name}-sumo && zmerge ship runs/{name} --name {name} --sumo results/{name}-sumo"),
        fast_eval={k: summary.get("final_eval", {}).get(k) for k, _, _ in CARD_METRICS},
        accel_thresholds=accel_thresholds(cfg.metrics), sumo=score_table(rows))
    (dest / CARD_FILE).write_text(json.dumps(card, indent=2, default=float) + "\n")
    write_readme(policies)
    return dest


def cards(policies: str | Path = "policies") -> list[dict]:
    """The card of every shipped policy under ``policies`` (folders holding ``card.json``), by name; the retrain
    command is the folder's (``retrain_command``: a card written before a ``LEGACY_DEFAULTS`` change gains it)."""
    root = Path(policies)
    out = []
    for p in sorted(root.iterdir()) if root.is_dir() else []:
        if (p / CARD_FILE).is_file():
            card = _read_json(p / CARD_FILE)
            out.append({**card, "retrain_command": retrain_command(p, card["name"], card.get("retrain_command"))})
    return out


def _cell(metrics: dict, key: str, fmt: str) -> str:
    m = metrics.get(key)
    if m is None or not math.isfinite(m["mean"]):
        return "-"
    return f"{fmt.format(m['mean'])} ± {fmt.format(m['std'])}"


def _minutes(seconds) -> str:
    return f"{seconds / 60:.1f} min" if isinstance(seconds, (int, float)) else "?"


def format_readme(all_cards: list[dict]) -> str:
    from zmerge_jax.config import MetricsConfig
    from zmerge_jax.metrics import accel_labels, accel_thresholds

    lines = ["# Shipped policies", "",
             "Trained policies, loadable as they are (no training needed):", "", "```bash",
             "zmerge eval --checkpoint policies/NAME --pr 0.6               # fast simulator, beside keep and rule",
             "zmerge sumo-eval --checkpoint policies/NAME --pr 0.6 --seeds 3 --first-seed 5001 --duration 600   # SUMO",
             "```", "",
             "Each folder holds `policy.msgpack` (networks, observation layout, configuration), `config.yaml`, the "
             "run's `eval.csv` and `summary.json`, and `card.json`, from which this file is written by "
             "`zmerge ship` (`zmerge ship --card-only` rewrites it). `tests/test_shipped_policies.py` loads every "
             "policy here, checks its observation layout against the code and drives it a few SUMO steps; when the "
             "layout changes it fails and names the command to retrain. Do not edit this file by hand.", ""]
    if not all_cards:
        lines += ["No policy is shipped yet.", ""]
        return "\n".join(lines)
    lines += ["| policy | method | steps | training time | commit | observation layout |",
              "|---|---|---|---|---|---|"]
    for c in all_cards:
        lines.append(f"| `{c['name']}` | {c['method']} | {c['step']} of {c['total_steps']} ({c['stopped_by']}) | "
                     f"{_minutes(c['train_wall_s'])} | `{c['commit']}` | `{c['obs_layout']}` |")
    for c in all_cards:
        lines += ["", f"## `{c['name']}` ({c['method']})", "",
                  "- trained by: " + (f"`{c['train_command']}`" if c["train_command"] else
                                       "(command not recorded; the whole configuration is its `config.yaml`)"),
                  f"- retrain: `{c['retrain_command']}`, then `{c['ship_command']}`",
                  f"- commit `{c['commit']}` ({c['commit_of']}), {c['step']} steps, {_minutes(c['train_wall_s'])} "
                  f"wall-clock (summary.json's `wall_s`)", ""]
        if not c["sumo"]:
            lines += ["No SUMO scores on this card yet (ship it with `--sumo`).", ""]
            continue
        labels = accel_labels(c.get("accel_thresholds") or accel_thresholds(MetricsConfig()))  # older cards: defaults
        head = ["PR", "SUMO seeds", "s"] + [label.format(**labels) for _, label, _ in CARD_METRICS]
        lines += ["SUMO, mean ± std over seeds:", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for s in c["sumo"]:
            seeds = s["seeds"]
            span = f"{seeds[0]}-{seeds[-1]}" if seeds == list(range(seeds[0], seeds[-1] + 1)) and len(seeds) > 1 \
                else ",".join(map(str, seeds))
            lines.append(f"| {s['pr']:g} | {span} | {s['duration_s']:g} | "
                         + " | ".join(_cell(s["metrics"], k, f) for k, _, f in CARD_METRICS) + " |")
        lines.append("")
    return "\n".join(lines)


def write_readme(policies: str | Path = "policies") -> Path:
    path = Path(policies) / README
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(format_readme(cards(policies)))
    return path


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("ship", help="copy a trained run into policies/NAME (only what loading needs) with its card",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", nargs="?", type=Path, help="the trained run folder")
    p.add_argument("--name", default=None, help="folder under --policies (default: the method)")
    p.add_argument("--policies", type=Path, default=Path("policies"), help="where policies are shipped (default: %(default)s)")
    p.add_argument("--sumo", action="append", type=Path, default=[], metavar="DIR",
                   help="a sumo-eval --out folder of this run, or a zmerge reproduce output (repeatable)")
    p.add_argument("--command", default=None, help="the command that trained the run (default: inferred)")
    p.add_argument("--commit", default=None, help="the commit that trained it (default: HEAD of the working directory)")
    p.add_argument("--card-only", action="store_true", help="only rewrite --policies/README.md from the cards")
    p.set_defaults(func=main)
    return p


def main(args) -> int:
    from zmerge_jax.config import ConfigError

    try:
        if args.card_only:
            print(f"wrote {write_readme(args.policies)}")
            return 0
        if args.run is None:
            raise ShipError("give the run folder to ship (or --card-only)")
        name = args.name
        if name is None:
            from zmerge_jax.policy import policy_file, read_file
            name = read_file(policy_file(args.run))[0]["method"]
        dest = ship(args.run, name, args.policies, tuple(args.sumo), args.command, args.commit)
    except (ShipError, ConfigError) as err:
        print(f"zmerge ship: {err}", file=sys.stderr)
        return 2
    files = sorted(p.name for p in dest.iterdir())
    print(f"shipped {args.run} -> {dest}: {', '.join(files)} "
          f"({sum(p.stat().st_size for p in dest.iterdir()) / 1e3:.0f} KB); card: {Path(args.policies) / README}")
    return 0
