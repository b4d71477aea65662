"""The paper's seven claims, each checked against this run's paired trials.

Every comparison is a paired difference A − B with a 95 % interval and the smallest difference
the run could detect (`chi0.eval.compare`): exact McNemar for success on one training seed,
paired bootstrap for score / throughput / retries, and a hierarchical bootstrap (seeds, then
trials) when the recipe ran several training seeds. A comparison *holds* when its interval
excludes 0 in the claimed direction, *fails* when it excludes 0 the other way, and is
*inconclusive* otherwise. A claim is *supported* when every comparison holds, *contradicted*
when any fails, and *inconclusive* otherwise — reported with the detectable difference, so
"inconclusive" says how large an effect this run could have seen.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from chi0.arithmetic.strategies import NEEDS_LOSS
from chi0.eval.compare import (
    Comparison,
    PairedSample,
    claim_verdict,
    compare_estimates,
    compare_paired,
    compare_records,
    pair_records,
)
from chi0.eval.records import TrialRecord, read_records
from chi0.recipe.config import VARIANTS
from chi0.utils.stats import mean_and_se, se_of

CLAIMS = {
    1: "Every merge beats the single best candidate and the full-data model",
    2: "OOD validation beats in-domain validation for choosing merge weights",
    3: "Greedy is the best merge strategy",
    4: "Stage advantage is more stable (lower MSTD, higher SFR) than the value baseline, and its policy is better",
    5: "Heuristic DAgger raises success, at a higher retry cost",
    6: "Smoothing beats temporal ensembling and RTC; smoothing + RTC is best",
    7: "Performance grows as pillars are added; full χ0 is far above the baseline (paper: ~2.5× success)",
}


class _Seeds:
    """The step outputs of every training seed, with each model's trial records per seed."""

    def __init__(self, outputs_by_seed: Sequence[dict[str, Any]]) -> None:
        if not outputs_by_seed:
            raise ValueError("evaluate_claims: no recipe outputs")
        self.runs = list(outputs_by_seed)
        self.first = self.runs[0]
        self._cache: dict[str, list[TrialRecord]] = {}
        self.score_log: list[Comparison] = []

    def models(self) -> dict[str, Any]:
        return self.first["evaluate"]["models"]

    def records(self, name: str, more: str | None = None) -> list[list[TrialRecord]]:
        """`name`'s evaluation records per seed; with `more`, followed by that step's further trials of it
        (a step whose outputs are {"models": {name: {"records": ...}}}, absent in older runs)."""
        out = []
        for run in self.runs:
            paths = [run["evaluate"]["models"][name]["records"]]
            if more and name in run.get(more, {}).get("models", {}):
                paths.append(run[more]["models"][name]["records"])
            out.append([r for path in paths for r in self._read(str(path))])
        return out

    def _read(self, path: str) -> list[TrialRecord]:
        if path not in self._cache:
            self._cache[path] = read_records(path)
        return self._cache[path]

    def sr(self, label: str, a: str, b: str) -> Comparison:
        return self.pair(label, self.records(a), self.records(b))

    def pair(self, label: str, a: list[list[TrialRecord]], b: list[list[TrialRecord]]) -> Comparison:
        """Success A vs B; the same pair on task score is kept for the claim's secondary verdict."""
        self.score_log.append(compare_records(label.replace("SR ", "score ", 1), "average_score", a, b))
        return compare_records(label, "success_rate", a, b)


def _group_sample(seeds: _Seeds, group_a: list[str], group_b: list[str], metric: str = "success") -> list[PairedSample]:
    """Per seed: per trial, mean success (or score) of the variants in group A minus that of group B (paired)."""
    samples = []
    for s in range(len(seeds.runs)):
        def per_trial(names: list[str], s: int = s) -> np.ndarray:
            recs = [seeds.records(n)[s] for n in names]
            ref = recs[0]
            rows = [np.array([getattr(r, metric) for r in pair_records(ref, other, where=n)[1]], float)
                    for n, other in zip(names, recs)]
            return np.mean(rows, axis=0)

        ref_a = seeds.records(group_a[0])[s]
        ref_b = seeds.records(group_b[0])[s]
        pair_records(ref_a, ref_b, where=f"{group_a[0]} vs {group_b[0]}")  # same trial seeds on both sides
        samples.append(PairedSample(per_trial(group_a), per_trial(group_b), scale=100.0 if metric == "success" else 1.0))
    return samples


def _buffer_records(cells: list[dict[str, Any]], buffer: str, delay: int | None) -> list[TrialRecord]:
    row = next(c for c in cells if c["buffer"] == buffer and (delay is None or c["delay"] == delay))
    if "trials" not in row:
        raise ValueError(f"buffers table: cell {buffer} d={row['delay']} has no per-trial outcomes "
                         "(made by an older chi0); rerun the buffers step")
    return [TrialRecord(task="buffers", variant=buffer, success=t["success"], duration_s=t["duration_s"],
                        retries=t["retries"], seed=t["seed"], score=t["score"]) for t in row["trials"]]


def evaluate_claims(outputs: dict[str, Any] | Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every claim with its paired comparisons and verdict, from the recipe's step outputs
    (one dict, or one per training seed)."""
    seeds = _Seeds([outputs] if isinstance(outputs, dict) else outputs)
    first = seeds.first
    models = seeds.models()
    ma_val = first["model_arithmetic"]["validation"]
    strategies = [k for k in ma_val["ood"] if k not in ("single_best", "full_data")]
    claims: list[dict[str, Any]] = []

    def add(n: int, comps: list[Comparison], **extra: Any) -> None:
        # secondary: the same trial pairs on task score (milestone credit), which still separates
        # variants on a long task where few trials reach full success
        score = list(seeds.score_log)
        seeds.score_log.clear()
        claims.append({"claim": n, "text": CLAIMS[n], "verdict": claim_verdict(comps),
                       "comparisons": [c.to_dict() for c in comps],
                       "score_verdict": claim_verdict(score) if score else None,
                       "score_comparisons": [c.to_dict() for c in score], **extra})

    # 1: success in simulation; OOD validation loss (lower is better) reported beside it
    comps = [seeds.sr(f"SR {st} > {ref.split('/')[-1]}", f"ma/ood/{st}", ref)
             for st in strategies for ref in ("ma/single_best", "ma/full_data")]
    loss_comps = []
    for st in strategies:
        for ref in ("single_best", "full_data"):
            if ref in ma_val["ood"]:
                per_seed = [r["model_arithmetic"]["validation"]["ood"] for r in seeds.runs]
                # over training seeds, by the one rule: one seed has no SE, so the verdict is inconclusive
                # rather than decided on a point estimate
                a = mean_and_se([v[st]["loss"] for v in per_seed])
                b = mean_and_se([v[ref]["loss"] for v in per_seed])
                loss_comps.append(compare_estimates(f"OOD loss {st} < {ref}", "ood_loss", a, b, claimed="less",
                                                    n=len(per_seed)))
    add(1, comps, loss_comparisons=[c.to_dict() for c in loss_comps], loss_verdict=claim_verdict(loss_comps))

    # 2: the same strategy chosen on OOD vs in-domain validation; only the strategies whose weights come from a
    # validation loss (the average's are fixed: both sides are the same model, a tie by construction)
    comps = [seeds.sr(f"SR {st}: OOD > in-domain", f"ma/ood/{st}", f"ma/in_domain/{st}")
             for st in strategies if st in NEEDS_LOSS and f"ma/in_domain/{st}" in models]
    add(2, comps)

    # 3: greedy vs every other strategy (OOD validation)
    comps = [seeds.sr(f"SR greedy > {st}", "ma/ood/greedy", f"ma/ood/{st}")
             for st in strategies if st != "greedy"] if "greedy" in strategies else []
    add(3, comps)

    # 4: estimator stability (independent estimates over episodes) + policy quality (paired trials)
    rows = first["stage_advantage"]["rows"]
    comps = []
    if "stage" in rows and "value" in rows:
        for key, claimed, text in (("mstd", "less", "MSTD stage < value"), ("sfr", "greater", "SFR stage > value")):
            st, va = rows["stage"][key], rows["value"][key]
            comps.append(compare_estimates(text, key, (st["mean"], se_of(st)), (va["mean"], se_of(va)),
                                           claimed=claimed))
    comps.append(seeds.sr("SR stage-conditioned policy > value-conditioned", "grid/SA", "sa/value"))
    add(4, comps)

    # 5: heuristic DAgger vs demonstrations only (retries claimed higher), on the grid's trials and the
    # dagger_trials step's further ones where it ran
    heuristic = seeds.records("dagger/heuristic", more="dagger_trials")
    demos = seeds.records("grid/baseline", more="dagger_trials")
    comps = [seeds.pair("SR +heuristic DAgger > demos only", heuristic, demos),
             compare_records("retries +heuristic DAgger > demos only", "retry_cost", heuristic, demos, claimed="greater")]
    add(5, comps)

    # 6: buffers at the recipe's injected delay, paired over the buffer table's episodes
    delay = first.get("_config", {}).get("latency")
    cells_by_seed = [r["buffers"]["cells"] for r in seeds.runs]
    at = {c["buffer"] for c in cells_by_seed[0] if delay is None or c["delay"] == delay}
    if not at:
        delay = None
        at = {c["buffer"] for c in cells_by_seed[0]}

    def buf(a: str, b: str) -> Comparison:
        return seeds.pair(f"SR {a} > {b}", [_buffer_records(c, a, delay) for c in cells_by_seed],
                          [_buffer_records(c, b, delay) for c in cells_by_seed])

    comps = []
    if {"smoothing", "temporal_ensembling", "rtc", "smoothing+rtc"} <= at:
        comps += [buf("smoothing", "temporal_ensembling"), buf("smoothing", "rtc")]
        comps += [buf("smoothing+rtc", b) for b in sorted(at) if b != "smoothing+rtc"]
    add(6, comps, delay=delay)

    # 7: mean success by number of pillars (paired per trial); χ0 vs baseline
    by_count: dict[int, list[str]] = {}
    for variant, pillars in VARIANTS.items():
        by_count.setdefault(len(pillars), []).append(f"grid/{variant}")
    comps = [compare_paired(f"mean SR with {k + 1} pillar(s) > with {k}", "success_rate",
                            _group_sample(seeds, by_count[k + 1], by_count[k]))
             for k in sorted(by_count)[:-1]]
    seeds.score_log += [compare_paired(f"mean score with {k + 1} pillar(s) > with {k}", "average_score",
                                       _group_sample(seeds, by_count[k + 1], by_count[k], metric="score"))
                        for k in sorted(by_count)[:-1]]
    chi0 = seeds.sr("SR χ0 > baseline", "grid/chi0", "grid/baseline")
    comps.append(chi0)
    ratio = chi0.a / chi0.b if chi0.b > 0 else float("inf") if chi0.a > 0 else float("nan")
    add(7, comps, chi0_over_baseline=ratio)
    return claims
