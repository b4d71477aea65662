"""Does OOD validation loss rank merges the way simulated success does? (issue 19, 3b)

Runs the recipe's Model Arithmetic step (4 subset candidates fine-tuned from the pretrained base,
merges chosen on the OOD heuristic-DAgger validation set, the full-data model), then evaluates every
candidate, merge and baseline on the same paired trials, and reports the Spearman rank correlation
between OOD validation loss and success rate (and score), with a bootstrap interval over trials.

    .venv/bin/python scripts/investigations/ma_loss_vs_success.py --work runs/ma_rank --data runs/tda_ablation [--trials 40]
    .venv/bin/python scripts/investigations/ma_loss_vs_success.py --work runs/ma_lr1e-3 --data runs/tda_ablation --fine-tune-lr 1e-3

`--fine-tune-lr` asks the recipe's next question: do candidates fine-tuned at a lower rate stay close enough to
the pretrained base for their average to work (the paper run's averages sit at 2 % against 33 % single best)?

`--data` is a folder holding `demos/`, `heuristic/` and `base/` (e.g. tda_data_ablation.py's); the
candidates get the recipe's own training settings (`chi0.recipe.pipeline.train_overrides`). Resumable; writes
`<work>/ma_rank.json` and `<work>/ma_rank.md`. Public chi0 APIs only (docs/eval.md "Findings").
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from scipy import stats

from chi0.arithmetic import WorkflowConfig, run_model_arithmetic
from chi0.data import open_dataset, select_episodes
from chi0.eval.records import read_records
from chi0.eval.sim import SimTrialConfig, run_sim_trials
from chi0.recipe.config import RecipeConfig
from chi0.recipe.parts import train_checkpoint
from chi0.recipe.pipeline import train_overrides
from chi0.utils import atomic_write_text, write_json


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/ma_rank")
    ap.add_argument("--data", default="runs/tda_ablation")
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--train-steps", type=int, default=600)
    ap.add_argument("--fine-tune-lr", type=float, default=None,
                    help="peak learning rate of the candidates' fine-tunes (default: the trainer's 4e-3)")
    args = ap.parse_args()

    torch.set_num_threads(1)  # small models: one thread, like the recipe's workers

    cfg = RecipeConfig(train_steps=args.train_steps, fine_tune_lr=args.fine_tune_lr, workers=1)
    data, work = Path(args.data), Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    heur = data / "heuristic"
    n = open_dataset(heur).num_episodes
    ood = work / "ood_val"
    if not (ood / "meta" / "info.json").is_file():
        select_episodes(heur, list(range(n // 2)), ood, overwrite=True)
    wcfg = WorkflowConfig(n_subsets=cfg.n_subsets, seed=42, val_episodes=max(2, cfg.demo_episodes // 10),
                          strategies=["average", "inverse_loss", "gradient_descent", "greedy", "greedy_soup"],
                          train_overrides=train_overrides(cfg, str(data / "base")), full_baseline=True,
                          batch_size=cfg.batch_size, num_batches=cfg.merge_val_batches, gd_iterations=cfg.gd_iterations)
    report = run_model_arithmetic(data / "demos", work / "ma", wcfg, ood_val=ood,
                                  train_many=lambda jobs: [train_checkpoint(*j) for j in jobs])
    rows = report["validation"]["ood"]["models"]
    losses = report["validation"]["ood"]["candidate_losses"]
    entries: dict[str, dict] = {f"candidate_{i}": {"loss": loss, "checkpoint": c}
                                for i, (loss, c) in enumerate(zip(losses, report["candidates"]))}
    for name, row in rows.items():
        if name != "single_best":
            entries[name] = {"loss": row["loss"], "checkpoint": row["checkpoint"]}
    for name, e in entries.items():
        path = work / f"trials_{name}.jsonl"
        if not path.is_file() or len(read_records(path)) != args.trials:
            path.unlink(missing_ok=True)
            run_sim_trials(e["checkpoint"], path, SimTrialConfig(
                task=cfg.task, buffer="sync", latency=0, trials=args.trials, seed=40_000, variant=name,
                perturbations={"slip_prob": cfg.slip_prob}, request_every=cfg.request_every))
        recs = read_records(path)
        e["success"] = np.array([r.success for r in recs], float)
        e["score"] = np.array([r.score or 0.0 for r in recs], float)

    names = list(entries)
    loss = np.array([entries[k]["loss"] for k in names])
    out: dict = {"trials": args.trials, "train_steps": args.train_steps, "fine_tune_lr": args.fine_tune_lr, "models": {}}
    for metric in ("success", "score"):
        per = np.stack([entries[k][metric] for k in names])  # [models, trials], paired columns
        mean = per.mean(axis=1)
        rho = float(stats.spearmanr(-loss, mean).statistic)  # + : lower loss, higher success
        # Trials are paired across models (same seeds): resample trial indices, all models at once.
        boot = stats.bootstrap((np.arange(per.shape[1]),),
                               lambda idx, per=per: stats.spearmanr(-loss, per[:, idx].mean(axis=1)).statistic,
                               vectorized=False, n_resamples=2000, method="percentile", confidence_level=0.95,
                               random_state=np.random.default_rng(0))
        lo, hi = boot.confidence_interval
        out[f"spearman_{metric}"] = {"rho": rho, "low": float(lo), "high": float(hi)}
    for k in names:
        out["models"][k] = {"ood_loss": float(entries[k]["loss"]), "success_rate": 100 * float(entries[k]["success"].mean()),
                            "score": float(entries[k]["score"].mean())}
    write_json(work / "ma_rank.json", out)
    lines = ["| model | OOD val loss | SR % | score |", "|---|---|---|---|"]
    for k in sorted(names, key=lambda k: entries[k]["loss"]):
        m = out["models"][k]
        lines.append(f"| {k} | {m['ood_loss']:.4f} | {m['success_rate']:.1f} | {m['score']:.1f} |")
    for metric in ("success", "score"):
        s = out[f"spearman_{metric}"]
        lines.append(f"\nSpearman ρ(−OOD loss, {metric}) = {s['rho']:+.2f} [{s['low']:+.2f}, {s['high']:+.2f}] "
                     f"(95 % bootstrap over trials, {len(names)} models × {args.trials} paired trials)")
    atomic_write_text(work / "ma_rank.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
