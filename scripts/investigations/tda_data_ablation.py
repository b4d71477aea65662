"""Which part of the TDA training data degrades the TDA policy even at delay 0? (issue 19, 3b)

A controlled ablation on the recipe's own data: every arm fine-tunes the same pretrained base
with the same seed and steps, on one more ingredient of the TDA data than the arm before it,
and is evaluated on the same paired trials (sync buffer, delay 0, the recipe's slips).

    .venv/bin/python scripts/investigations/tda_data_ablation.py --work runs/tda_ablation [--trials 40]
    .venv/bin/python scripts/investigations/tda_data_ablation.py --work /tmp/abl --profile quick --trials 2  # wiring

Resumable: every dataset and checkpoint is reused when present. Writes `<work>/ablation.json`
and `<work>/ablation.md` (paired differences against the demos-only arm, chi0.eval.compare).
Public chi0 APIs only (docs/eval.md "Findings" has the results).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from chi0.dagger import DaggerCollectConfig
from chi0.dagger import collect as dagger_collect
from chi0.data import open_dataset, select_episodes, with_constant_columns
from chi0.data.augment import MirrorConfig, TimeScaleConfig, mirror_dataset, time_scale_dataset
from chi0.deploy.jobs import load_any_policy
from chi0.eval.compare import compare_records
from chi0.eval.records import read_records
from chi0.eval.sim import SimTrialConfig, run_sim_trials
from chi0.recipe.config import RecipeConfig, profile_config
from chi0.recipe.parts import make_deploy_runner, train_checkpoint
from chi0.recipe.pipeline import merge_aligned, train_overrides
from chi0.sim.collect import CollectConfig, collect
from chi0.sim.tasks import mirrored_task
from chi0.train import TrainConfig
from chi0.utils import atomic_write_text, write_json

ARMS = {
    "demos": ("demos",),
    "+heuristic": ("demos", "heuristic"),
    "+heuristic+standard": ("demos", "heuristic", "standard"),
    "+heuristic+standard+mirror": ("demos", "heuristic", "standard", "mirror"),
    "+heuristic+standard+time_scale": ("demos", "heuristic", "standard", "time_scale"),
    "TDA (all four)": ("demos", "heuristic", "standard", "mirror", "time_scale"),
}


def fine_tune_config(cfg: RecipeConfig, base: str | None, steps: int | None = None) -> TrainConfig:
    """The recipe's own training settings (chi0.recipe.pipeline.train_overrides), so each arm trains as
    the recipe's TDA policy does."""
    return TrainConfig(**train_overrides(cfg, base, steps))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="runs/tda_ablation")
    ap.add_argument("--trials", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-steps", type=int, default=None, help="default: the profile's")
    ap.add_argument("--profile", default=None, help="a recipe profile's sizes (e.g. quick); default: the recipe's")
    ap.add_argument("--arms", default=",".join(ARMS))
    args = ap.parse_args()

    torch.set_num_threads(1)  # small models: one thread, like the recipe's workers

    sizes = {"seed": args.seed, "workers": 1} | ({} if args.train_steps is None else {"train_steps": args.train_steps})
    cfg = profile_config(args.profile, **sizes) if args.profile else RecipeConfig(**sizes)
    tag = "" if cfg.train_steps == RecipeConfig().train_steps else f"_steps{cfg.train_steps}"  # other budgets
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)

    def have(p: Path) -> bool:
        return (p / "meta" / "info.json").is_file()

    pre = work / "pretrain_demos"
    if not have(pre):
        collect(pre, CollectConfig(task=cfg.pretrain_task or mirrored_task(cfg.task), episodes=cfg.pretrain_episodes, obs="state",
                                   seed=cfg.seed + 50_000, workers=1, overwrite=True))
    base = str(train_checkpoint(pre, work / "base", fine_tune_config(cfg, None, steps=cfg.pretrain_steps)))
    demos = work / "demos"
    if not have(demos):
        collect(demos, CollectConfig(task=cfg.task, episodes=cfg.demo_episodes, obs="state", seed=cfg.seed,
                                     operators=cfg.operators, workers=1, overwrite=True))  # as the recipe's
    demos_i = with_constant_columns(demos, work / "demos_intervention", {"intervention": 1})
    heur = work / "heuristic"
    if not have(heur):
        dagger_collect(heur, DaggerCollectConfig(task=cfg.task, mode="heuristic", episodes=cfg.heuristic_episodes,
                                           seed=cfg.seed + 10_000, obs="state"))
    n_heur = open_dataset(heur).num_episodes
    heur_train = work / "heuristic_train"
    if not have(heur_train):
        select_episodes(heur, list(range(n_heur // 2, n_heur)), heur_train, overwrite=True)

    def demos_policy() -> Path:
        return train_checkpoint(demos_i, work / f"policy_demos{tag}", fine_tune_config(cfg, base))

    standard = work / "standard"
    if not have(standard):
        dagger_collect(standard, DaggerCollectConfig(task=cfg.task, mode="standard", episodes=cfg.standard_episodes,
                                               seed=cfg.seed + 20_000, obs="state", keep_failed=True),
                       policy=load_any_policy(str(demos_policy()), seed=cfg.seed),
                       runner=make_deploy_runner("smoothing+rtc", cfg.latency, request_every=cfg.request_every))

    def dataset(parts: tuple[str, ...]) -> Path:
        name = "data_" + "_".join(parts)
        out = work / name
        if have(out):
            return out
        sources = [demos_i] + [{"heuristic": heur_train, "standard": standard}[p] for p in parts
                               if p in ("heuristic", "standard")]
        cur = sources[0] if len(sources) == 1 else merge_aligned(sources, work / (name + "_merged"), work)
        if "mirror" in parts:
            nxt = work / (name + "_mirror")
            if not have(nxt):
                mirror_dataset(cur, nxt, config=MirrorConfig(ratio=cfg.mirror_ratio, merge=True,
                                                             environment_state="poses", seed=cfg.seed),
                               overwrite=True)
            cur = nxt
        if "time_scale" in parts:
            nxt = work / (name + "_ts")
            if not have(nxt):
                time_scale_dataset(cur, nxt, config=TimeScaleConfig(factor=2, ratio=cfg.time_scale_ratio, merge=True,
                                                                    seed=cfg.seed), overwrite=True)
            cur = nxt
        return cur

    records: dict[str, list] = {}
    frames: dict[str, int] = {}
    for arm in [a for a in args.arms.split(",") if a]:
        parts = ARMS[arm]
        data = dataset(parts)
        frames[arm] = open_dataset(data).num_frames
        ckpt = demos_policy() if parts == ("demos",) else train_checkpoint(
            data, work / ("policy_" + "_".join(parts) + tag), fine_tune_config(cfg, base))
        path = work / f"trials_{'_'.join(parts)}{tag}.jsonl"
        done = read_records(path) if path.is_file() else []
        if len(done) != args.trials:
            path.unlink(missing_ok=True)
            run_sim_trials(str(ckpt), path, SimTrialConfig(
                task=cfg.task, buffer="sync", latency=0, trials=args.trials, seed=cfg.seed + 40_000, variant=arm,
                perturbations={"slip_prob": cfg.slip_prob}, request_every=cfg.request_every))
        records[arm] = read_records(path)

    ref_arm = next(iter(records))  # differences are against the first arm run
    ref = records[ref_arm]
    rows = []
    for arm, recs in records.items():
        sr = 100.0 * sum(r.success for r in recs) / len(recs)
        row = {"arm": arm, "frames": frames[arm], "trials": len(recs), "success_rate": sr,
               "score": sum(r.score or 0.0 for r in recs) / len(recs)}
        if arm != ref_arm:
            for metric in ("success_rate", "average_score"):
                c = compare_records(f"{arm} vs {ref_arm}", metric, [recs], [ref])
                row[f"{metric}_vs_ref"] = c.to_dict()
        rows.append(row)
    write_json(work / f"ablation{tag}.json", {"reference": ref_arm, "rows": rows, "seed": cfg.seed,
                                              "trials": args.trials, "train_steps": cfg.train_steps})
    lines = [f"| arm | frames | SR % | score | ΔSR vs {ref_arm} [95 % CI] | detectable ΔSR |", "|---|---|---|---|---|---|"]
    for r in rows:
        c = r.get("success_rate_vs_ref")
        ci = "—" if c is None else f"{c['diff']:+.1f} [{c['low']:+.1f}, {c['high']:+.1f}] ({c['status']})"
        mdd = "—" if c is None else f"{c['mdd']:.1f}"
        lines.append(f"| {r['arm']} | {r['frames']} | {r['success_rate']:.1f} | {r['score']:.1f} | {ci} | {mdd} |")
    atomic_write_text(work / f"ablation{tag}.md", "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
