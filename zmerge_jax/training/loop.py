"""The host side of training: chunks, progress bar, logs, evaluations, checkpoints, ``--resume``.

``run_training(cfg, out)`` writes into ``out``:

- ``config.yaml``: the run's configuration;
- ``train.csv``: one row per chunk (losses, Q-values, epsilon, each reward term per agent-step, ramp success,
  AV collisions, speed, buffer fill);
- ``eval.csv``: one row per greedy evaluation on the evaluation roads (``train.eval_*``), and
  ``reference.json``: the keep and rule policies on the same roads;
- ``tb/``: the same scalars as TensorBoard event files;
- ``checkpoint.msgpack`` / ``policy.msgpack`` every ``train.checkpoint_every`` steps, at the end, at the time
  limit and on Ctrl-C (see ``checkpoint``); ``learning_curve.png`` and ``summary.json`` at the end;
- ``best_policy.msgpack``: the networks at the evaluation with the highest ``BEST_METRIC`` so far (a policy
  file: ``zmerge eval|sumo-eval --checkpoint RUN/best_policy.msgpack``), so that a run whose greedy policy
  falls off later in training (docs/results.md, *A longer budget*) keeps its best.

``resume=True`` continues from ``checkpoint.msgpack`` bit for bit (the PRNG key, buffer and environments are
in it) and drops log rows written after that checkpoint (and ``best_policy.msgpack`` if it was written after
it: the best is then counted again from the resumed step).
"""
from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import jax
import numpy as np
import yaml

from zmerge_jax.config import Config, to_dict
from zmerge_jax.metrics import accel_thresholds, summarize, summarize_agents
from zmerge_jax.policy import (BEST_POLICY_FILE, CHECKPOINT_FILE, CheckpointError, load_policy, read_file,
                               save_policy)
from zmerge_jax.training import checkpoint
from zmerge_jax.training.train import UPDATE_KEYS, Trainer

HEADLINE = ("ramp_success_rate_pct", "average_speed_mps", "av_collision_rate_pct", "reward_per_agent_step")
BEST_METRIC = "reward_per_agent_step"   # the evaluation figure that picks best_policy.msgpack: the objective itself


def flat_summary(series: dict, num_envs: int, num_steps: int, step_length: float) -> dict:
    """``summarize`` + ``summarize_agents`` as one flat dict of floats (reward terms as ``reward_<term>``)."""
    s = summarize(series, num_envs, num_steps, step_length)
    agents = summarize_agents(series)
    terms = agents.pop("reward_terms_per_agent_step")
    s.update(agents, **{f"reward_{k}": v for k, v in terms.items()})
    return {k: float(v) for k, v in s.items()}


def chunk_row(series: dict, cfg: Config) -> dict:
    """One ``train.csv`` row from a chunk's per-step metrics."""
    row = flat_summary(series, cfg.train.num_envs, len(series["epsilon"]), cfg.sim.step_length)
    learning = np.asarray(series["learning"], bool)
    for k in UPDATE_KEYS:
        row[k] = float(np.mean(np.asarray(series[k])[learning])) if learning.any() else float("nan")
    row.update(epsilon=float(series["epsilon"][-1]), buffer_size=float(series["buffer_size"][-1]),
               transitions=float(np.sum(series["transitions"])), agents_dropped=float(np.sum(series["agents_dropped"])))
    return row


class CsvLog:
    """Append-only CSV whose columns are fixed by the first row; ``truncate(step)`` drops later rows."""

    def __init__(self, path: Path):
        self.path, self.fields = path, None
        if path.is_file():
            with path.open() as f:
                self.fields = next(csv.reader(f), None)

    def truncate(self, step: int) -> None:
        if not self.path.is_file():
            return
        with self.path.open() as f:
            rows = list(csv.DictReader(f))
        keep = [r for r in rows if float(r["step"]) <= step]
        with self.path.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields)
            w.writeheader()
            w.writerows(keep)

    def write(self, row: dict) -> None:
        new = self.fields is None
        if new:
            self.fields = list(row)
        with self.path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(row)


def read_csv(path: Path) -> list[dict]:
    if not path.is_file():
        return []
    with path.open() as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def _config_differences(a: dict, b: dict, prefix="") -> list[str]:
    out = []
    for k in sorted(set(a) | set(b)):
        key = f"{prefix}{k}"
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _config_differences(va, vb, key + ".")
        elif va != vb:
            out.append(f"{key}: {va!r} in the checkpoint, {vb!r} now")
    return out


def best_so_far(out: Path) -> dict:
    """{step, score} of ``out/best_policy.msgpack`` against ``eval.csv`` (already truncated to the run's step):
    its row's ``BEST_METRIC``; a file whose step has no row (written after the checkpoint a resume starts
    from) is removed, and the best counts from scratch."""
    path = out / BEST_POLICY_FILE
    if path.is_file():
        step = read_file(path)[0]["step"]
        score = [r[BEST_METRIC] for r in read_csv(out / "eval.csv") if int(r["step"]) == step]
        if score:
            return dict(step=step, score=score[-1])
        path.unlink()
    return dict(step=None, score=-math.inf)


def evaluate_references(trainer: Trainer, key) -> dict:
    """The keep and rule policies on the evaluation roads (the same key as every evaluation)."""
    t = trainer.cfg.train
    return {name: flat_summary(jax.device_get(trainer.evaluate_reference(name, key)), t.eval_envs, t.eval_steps,
                               trainer.cfg.sim.step_length) for name in ("keep", "rule")}


def run_training(cfg: Config, out_dir: str | Path, resume: bool = False, progress: bool = True,
                 max_seconds: float | None = None, log=None) -> dict:
    """Train ``cfg`` into ``out_dir``; returns the summary (also written to ``summary.json``)."""
    from tqdm import tqdm

    log = log or (lambda msg: print(msg, file=sys.stderr))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = cfg.train
    trainer = Trainer.for_config(cfg)  # (its cfg has another train.total_steps: use ``cfg`` here)
    key = jax.random.PRNGKey(cfg.seed)
    eval_key = jax.random.PRNGKey(t.eval_seed)

    if resume:
        template = jax.eval_shape(trainer._init, key)
        meta, ts = checkpoint.restore(out, template, method=cfg.env.method)
        stored = dict(meta["config"])
        stored_train, now = dict(stored.get("train", {})), to_dict(cfg)
        stored_train["total_steps"] = now["train"]["total_steps"]  # a resumed run may be extended
        diff = _config_differences({**stored, "train": stored_train}, now)
        if diff:
            raise CheckpointError(f"{out} was trained with another configuration: " + "; ".join(diff[:5]))
        ts = jax.device_put(ts)
        log(f"resumed {out} at step {int(ts.step)}")
    else:
        if (out / CHECKPOINT_FILE).exists():
            raise CheckpointError(f"{out} already holds a run: pass --resume to continue it, or choose another --out")
        for p in (out / "train.csv", out / "eval.csv", out / BEST_POLICY_FILE):
            p.unlink(missing_ok=True)
        ts = trainer.init(key)
    train_log, eval_log = CsvLog(out / "train.csv"), CsvLog(out / "eval.csv")
    if resume:  # rows written after the checkpoint are dropped
        train_log.truncate(int(ts.step))
        eval_log.truncate(int(ts.step))
    (out / "config.yaml").write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
    best = best_so_far(out)

    ref_path = out / "reference.json"
    if ref_path.is_file():
        references = json.loads(ref_path.read_text())
    else:
        log("evaluating the keep and rule policies on the evaluation roads ...")
        references = evaluate_references(trainer, eval_key)
        ref_path.write_text(json.dumps(references, indent=2))

    try:
        from tensorboardX import SummaryWriter
        writer = SummaryWriter(str(out / "tb"), purge_step=int(ts.step) if resume else None)
    except ImportError:  # logs still go to CSV
        writer = None
        log("tensorboardX is not installed: TensorBoard logs are off (CSV logs are written)")

    def scalars(prefix, row, step):
        if writer is not None:
            for k, v in row.items():
                if k != "step" and np.isfinite(v):
                    writer.add_scalar(f"{prefix}/{k}", v, step)

    def evaluate(step, wall):
        series = jax.device_get(trainer.evaluate(ts.learner, eval_key))
        row = dict(step=step, wall_s=wall, **flat_summary(series, t.eval_envs, t.eval_steps, cfg.sim.step_length))
        eval_log.write(row)
        scalars("eval", row, step)
        if row[BEST_METRIC] > best["score"]:
            actor, q = jax.device_get((ts.learner.actor, ts.learner.q))
            save_policy(out, cfg, actor, q, step, name=BEST_POLICY_FILE)
            best.update(step=step, score=row[BEST_METRIC])
        return row

    step = int(ts.step)
    done_rows = read_csv(out / "train.csv") if resume else []
    wall0 = time.perf_counter() - (done_rows[-1]["wall_s"] if done_rows else 0.0)  # wall-clock of the whole run
    last_eval = None
    bar = tqdm(total=t.total_steps, initial=step, unit="step", disable=not progress, file=sys.stderr,
               desc=f"train {cfg.env.method} x{t.num_envs} envs")
    stopped_by = "total_steps"
    try:
        while step < t.total_steps:
            new_ts, series = trainer.run_chunk(ts)
            series = jax.device_get(series)
            prev, step = step, int(new_ts.step)
            wall = time.perf_counter() - wall0
            row = dict(step=step, wall_s=wall, **chunk_row(series, cfg))
            train_log.write(row)
            # Only now the chunk counts: a Ctrl-C before this line saves the previous state, whose resume drops
            # the row just written (rows after the checkpoint are dropped), so no row is lost or repeated.
            ts = new_ts
            scalars("train", row, step)
            bar.update(step - prev)
            bar.set_postfix(eps=f"{row['epsilon']:.2f}", q_loss=f"{row['q_loss']:.3f}",
                            success=f"{row['ramp_success_rate_pct']:.0f}%", reward=f"{row['reward_per_agent_step']:.3f}")
            done = step >= t.total_steps
            timed_out = max_seconds is not None and wall >= max_seconds
            if done or timed_out or step // t.eval_every > prev // t.eval_every:
                last_eval = evaluate(step, wall)
            if done or timed_out or step // t.checkpoint_every > prev // t.checkpoint_every:
                checkpoint.save(out, cfg, ts)
            if timed_out and not done:
                stopped_by = "time limit"
                break
    except KeyboardInterrupt:
        stopped_by = "interrupted"
        checkpoint.save(out, cfg, ts)
        log(f"\ninterrupted: checkpoint at step {int(ts.step)} in {out}; continue with --resume")
    finally:
        bar.close()
        if writer is not None:
            writer.close()

    if last_eval is None:
        last_eval = evaluate(int(ts.step), time.perf_counter() - wall0)
    # insertions that found every slot taken, over the whole run (train.csv, eval.csv) and the references
    starved = sum(r.get("slot_starved", 0.0) for r in read_csv(out / "train.csv") + read_csv(out / "eval.csv")
                  + list(references.values()))
    summary = dict(run=str(out), method=cfg.env.method, step=int(ts.step), total_steps=t.total_steps,
                   stopped_by=stopped_by, wall_s=time.perf_counter() - wall0, final_eval=last_eval,
                   references=references, beats_rule=beats(last_eval, references["rule"]), slot_starved=starved,
                   best_eval=dict(step=best["step"], metric=BEST_METRIC, score=best["score"],
                                  file=str(out / BEST_POLICY_FILE)))
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    try:
        plot_learning_curves(out)
    except Exception as err:  # a figure must never lose a finished run
        log(f"could not draw the learning curve: {err}")
    return summary


def score_checkpoint(path: str | Path, episodes: int | None = None, steps: int | None = None, seed: int | None = None,
                     pr: float | None = None, overrides: tuple = (), references: bool = True,
                     duration: float | None = None) -> dict:
    """A trained policy greedy on fresh evaluation roads of the fast simulator (``zmerge eval``).

    The run's own configuration, with ``train.eval_*`` replaced by the arguments given and then the
    ``section.key=value`` ``overrides`` (e.g. another ``surrogate``: the same policy in a calibrated
    simulator). ``duration`` (s) sets the steps instead of ``steps``. ``references``: also the keep and rule
    policies on the same roads.
    """
    from zmerge_jax.config import apply_overrides, from_dict, replace
    from zmerge_jax.rollout import policy_rollout

    cfg, policy = load_policy(path)  # the policy acts for every agent
    t = cfg.train
    if duration is not None:
        steps = int(round(duration / cfg.sim.step_length))
    cfg = replace(cfg, train=dict(eval_envs=episodes or t.eval_envs, eval_steps=steps or t.eval_steps,
                                  eval_seed=t.eval_seed if seed is None else seed,
                                  eval_penetration_rate=t.eval_penetration_rate if pr is None else pr))
    cfg = from_dict(Config, apply_overrides(to_dict(cfg), list(overrides)))
    trainer = Trainer.for_config(cfg)
    t = cfg.train
    key = jax.random.PRNGKey(t.eval_seed)
    series = jax.jit(lambda k: policy_rollout(trainer.env, policy, trainer.eval_params, t.eval_envs,
                                              t.eval_steps, k))(key)
    results = {"learned": flat_summary(jax.device_get(series), t.eval_envs, t.eval_steps, cfg.sim.step_length)}
    if references:
        results.update(evaluate_references(trainer, key))
    return dict(checkpoint=str(path), method=cfg.env.method, penetration_rate=t.eval_penetration_rate,
                accel_thresholds=accel_thresholds(cfg.metrics),
                max_vehicles=cfg.traffic.max_vehicles,
                episodes=t.eval_envs, steps=t.eval_steps, seed=t.eval_seed, overrides=list(overrides), results=results,
                beats_rule=beats(results["learned"], results["rule"]) if references else None)


def beats(policy: dict, rule: dict) -> bool:
    """The issue's yardstick: higher ramp success and higher average speed, AV collision rate no higher."""
    def num(d, k):
        v = d.get(k, float("nan"))
        return 0.0 if k == "av_collision_rate_pct" and not math.isfinite(v) else v
    return bool(num(policy, "ramp_success_rate_pct") > num(rule, "ramp_success_rate_pct")
                and num(policy, "average_speed_mps") > num(rule, "average_speed_mps")
                and num(policy, "av_collision_rate_pct") <= num(rule, "av_collision_rate_pct"))


def plot_learning_curves(run_dir: str | Path) -> Path:
    """``learning_curve.png``: the evaluation's headline metrics over steps, with keep and rule as lines."""
    import matplotlib.pyplot as plt  # only saved: any backend, Agg where there is no display

    run_dir = Path(run_dir)
    evals, train_rows = read_csv(run_dir / "eval.csv"), read_csv(run_dir / "train.csv")
    refs = json.loads((run_dir / "reference.json").read_text()) if (run_dir / "reference.json").is_file() else {}
    titles = {"ramp_success_rate_pct": "ramp success rate, %", "average_speed_mps": "average speed, m/s",
              "av_collision_rate_pct": "AV collision rate, %", "reward_per_agent_step": "reward per agent-step"}
    fig, axes = plt.subplots(2, 3, figsize=(14, 7))
    for ax, k in zip(axes.flat, HEADLINE):
        if evals:
            ax.plot([r["step"] for r in evals], [r[k] for r in evals], "o-", label="greedy (eval)")
        for name, style in (("rule", "--"), ("keep", ":")):
            if name in refs and math.isfinite(refs[name].get(k, float("nan"))):
                ax.axhline(refs[name][k], ls=style, color="k" if name == "rule" else "grey", label=name)
        ax.set_title(titles[k])
        ax.set_xlabel("step")
        ax.legend(fontsize=8)
    ax = axes.flat[4]
    if train_rows:
        steps = [r["step"] for r in train_rows]
        ax.plot(steps, [r["q_loss"] for r in train_rows], label="Q loss")
        ax.set_yscale("log")
        ax.set_title("Q loss (training)")
        ax.set_xlabel("step")
        ax2 = axes.flat[5]
        ax2.plot(steps, [r["reward_per_agent_step"] for r in train_rows], label="reward / agent-step")
        ax2.plot(steps, [r["epsilon"] for r in train_rows], label="epsilon")
        ax2.set_title("training (exploring)")
        ax2.set_xlabel("step")
        ax2.legend(fontsize=8)
    if evals:
        fig.suptitle(f"{run_dir.name}: {evals[-1]['wall_s'] / 60:.1f} min wall-clock to step {evals[-1]['step']:.0f}")
    fig.tight_layout()
    path = run_dir / "learning_curve.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
