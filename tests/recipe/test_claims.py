"""Claim verdicts from paired trial records: known toy cases for supported, contradicted and inconclusive."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chi0.eval.records import TrialRecord, append_records
from chi0.recipe.claims import evaluate_claims
from chi0.recipe.config import VARIANTS

N = 120
RATES = {"grid/baseline": 0.1, "grid/chi0": 0.9, "dagger/heuristic": 0.0, "sa/value": 0.3, "sa/direct": 0.3,
         "ma/single_best": 0.3, "ma/full_data": 0.1, "ma/ood/average": 0.4, "ma/ood/greedy": 0.4,
         "ma/in_domain/average": 0.4, "ma/in_domain/greedy": 0.4}
for _v, _p in VARIANTS.items():
    RATES.setdefault(f"grid/{_v}", {1: 0.35, 2: 0.6}.get(len(_p), 0.1))


def _outputs(folder: Path, seed: int, rates: dict[str, float]) -> dict:
    folder.mkdir(parents=True, exist_ok=True)
    u = np.random.default_rng(seed).random(N)  # trial difficulty shared by every model: paired trials
    models = {}
    for name, rate in rates.items():
        path = folder / (name.replace("/", "__") + ".jsonl")
        append_records(path, [TrialRecord(task="t", variant=name, success=bool(u[i] < rate), duration_s=10.0,
                                          retries=int(u[i] > 0.5) + (name == "dagger/heuristic"), seed=1000 + i,
                                          score=100.0 * float(u[i] < rate)) for i in range(N)])
        models[name] = {"records": str(path), "buffer": "sync", "indicator": None}
    val = {"average": {"loss": 0.6}, "greedy": {"loss": 0.5}, "single_best": {"loss": 0.55}, "full_data": {"loss": 0.7}}
    cells = []
    for buffer, rate in (("sync", 0.2), ("temporal_ensembling", 0.3), ("rtc", 0.3), ("smoothing", 0.3),
                         ("smoothing+rtc", 0.3)):
        cells.append({"buffer": buffer, "delay": 8, "trials": [
            {"seed": 5000 + i, "success": bool(u[i] < rate), "score": 100.0 * bool(u[i] < rate), "retries": 0, "duration_s": 8.0}
            for i in range(N)]})
    return {"evaluate": {"models": models},
            "model_arithmetic": {"validation": {"ood": val, "in_domain": val}},
            "stage_advantage": {"rows": {"stage": {"mstd": {"mean": 0.01, "se": 0.001}, "sfr": {"mean": 0.9, "se": 0.01}},
                                         "value": {"mstd": {"mean": 0.05, "se": 0.002}, "sfr": {"mean": 0.5, "se": 0.02}}}},
            "buffers": {"cells": cells}, "_config": {"latency": 8}}


def _by_claim(claims: list[dict]) -> dict[int, dict]:
    return {c["claim"]: c for c in claims}


def test_each_verdict_on_known_cases(tmp_path: Path) -> None:
    claims = _by_claim(evaluate_claims(_outputs(tmp_path, 0, RATES)))
    # χ0 0.9 vs baseline 0.1 and success rising with every pillar: supported
    assert claims[7]["verdict"] == "supported"
    assert claims[7]["chi0_over_baseline"] == pytest.approx(9.0, rel=0.3)
    # heuristic DAgger never succeeds where the baseline does: contradicted (more retries holds)
    assert [c["status"] for c in claims[5]["comparisons"]] == ["fails", "holds"]
    assert claims[5]["verdict"] == "contradicted"
    # greedy and average succeed on exactly the same trials: inconclusive, with what was detectable
    assert claims[3]["verdict"] == "inconclusive"
    assert claims[3]["comparisons"][0]["diff"] == 0 and claims[3]["comparisons"][0]["mdd"] > 0
    # buffers: smoothing ties TE and RTC -> inconclusive
    assert claims[6]["verdict"] == "inconclusive"
    # loss over training seeds: one seed has no SE (utils.stats.mean_and_se, the one rule), so no verdict is
    # drawn from a point estimate
    assert claims[1]["loss_verdict"] == "inconclusive"
    assert all(c["low"] is None for c in claims[1]["loss_comparisons"])
    for c in claims.values():
        for comp in c["comparisons"]:
            assert comp["low"] <= comp["diff"] <= comp["high"] or comp["low"] is None


def test_several_seeds_pool_with_per_seed_figures(tmp_path: Path) -> None:
    runs = [_outputs(tmp_path / f"s{s}", s, RATES) for s in range(3)]
    claims = _by_claim(evaluate_claims(runs))
    chi0 = claims[7]["comparisons"][-1]
    assert chi0["n_seeds"] == 3 and chi0["n_trials"] == 3 * N
    assert chi0["method"].startswith("hierarchical")
    assert len(chi0["per_seed"]) == 3 and all(p["diff"] > 50 for p in chi0["per_seed"])
    assert claims[7]["verdict"] == "supported"
    # loss: greedy < single_best and < full_data, average not < single_best; the same losses on every seed
    assert claims[1]["loss_verdict"] == "contradicted"


def test_a_seed_that_reverses_the_effect_makes_the_claim_inconclusive(tmp_path: Path) -> None:
    flipped = dict(RATES, **{"grid/chi0": 0.05})
    runs = [_outputs(tmp_path / "a", 0, RATES), _outputs(tmp_path / "b", 1, flipped),
            _outputs(tmp_path / "c", 2, RATES)]
    chi0 = _by_claim(evaluate_claims(runs))[7]["comparisons"][-1]
    assert chi0["per_seed"][1]["diff"] < 0 < chi0["per_seed"][0]["diff"]
    assert chi0["status"] == "inconclusive"  # seed-to-seed variation is in the interval


def _full(outputs: dict) -> dict:
    """The synthetic outputs plus the fields the report's pillar tables read."""
    from chi0.eval.summary import summarise_records

    for model in outputs["evaluate"]["models"].values():
        model.update(summarise_records(model["records"]), checkpoint="ckpt")
    for rows in outputs["model_arithmetic"]["validation"].values():
        for row in rows.values():
            row["alpha"] = None
    for row in outputs["stage_advantage"]["rows"].values():
        row.update(progress_spearman={"mean": 0.9, "se": 0.01}, indicator_agreement={"mean": 0.8, "se": 0.01})
    outputs["stage_advantage"]["comparison"] = "est/comparison.json"
    outputs["tda_data"] = {"frames": {"demos": 100}}
    outputs["buffers"]["policy"] = "ckpt"
    for c in outputs["buffers"]["cells"]:
        c.update(success_rate=float(np.mean([t["success"] for t in c["trials"]])), success_rate_se=0.0, score=0.0,
                 retries=0.0, mean_abs_jerk=0.0, boundary_jump=0.0)
    return outputs


def test_report_over_seeds_shows_each_seed(tmp_path: Path) -> None:
    from chi0.recipe.report import write_recipe_report

    runs = [_full(_outputs(tmp_path / f"s{s}", s, RATES)) for s in (3, 5)]
    config = {"task": "t", "obs": "state", "seed": 3, "trials": N, "latency": 8, "slip_prob": 0.01}
    payload = write_recipe_report(runs, tmp_path / "report", config=config, seconds={"x": 1.0}, seeds=[3, 5])
    md = (tmp_path / "report" / "report.md").read_text()
    assert "training seeds 3, 5" in md
    assert "## Per training seed" in md and "| seed 3 | seed 5 |" in md
    assert "seed 3: SR / score" in md
    assert payload["seeds"] == [3, 5]
    assert payload["models"]["grid/chi0"]["trials"] == 2 * N  # pooled over both seeds
    # the buffers table pools the seeds' episodes too, not just the first seed's
    for cell in payload["buffers"]:
        trials = [t for run in runs for c in run["buffers"]["cells"] if c["buffer"] == cell["buffer"]
                  for t in c["trials"]]
        assert cell["episodes"] == len(trials) == 2 * len(runs[0]["buffers"]["cells"][0]["trials"])
        assert cell["success_rate"] == pytest.approx(np.mean([t["success"] for t in trials]))
    assert "episodes pooled over the seeds" in md and "OOD val loss, mean ± SE over seeds" in md


def test_score_decides_where_no_trial_fully_succeeds(tmp_path: Path) -> None:
    """A long task where every variant fails on every trial: success cannot decide, task score can."""
    out = _outputs(tmp_path, 0, RATES)
    u = np.random.default_rng(7).random(N)
    for name, spec in out["evaluate"]["models"].items():
        path = Path(spec["records"])
        path.unlink()
        level = 60.0 if name == "grid/chi0" else 20.0
        append_records(path, [TrialRecord(task="t", variant=name, success=False, duration_s=30.0, retries=0,
                                          seed=1000 + i, score=level + 10.0 * u[i]) for i in range(N)])
    claims = _by_claim(evaluate_claims(out))
    from chi0.recipe.report import _range_lines, pooled_models, success_bound

    floor = " ".join(_range_lines(pooled_models([_full(out)])))
    assert "Success is at the floor" in floor and f"its {N} trials" in floor and "of 100" in floor
    assert _range_lines(pooled_models([_full(_outputs(tmp_path / "varied", 0, RATES))])) == []  # 10–90 % SR
    ceiling = _range_lines(pooled_models([_full(_outputs(tmp_path / "all", 0, dict.fromkeys(RATES, 1.0)))]))
    assert "Success is at the ceiling" in " ".join(ceiling)
    assert claims[7]["verdict"] == "inconclusive"  # 0 vs 0 successes
    chi0_score = next(c for c in claims[7]["score_comparisons"] if "χ0" in c["label"])
    assert chi0_score["status"] == "holds" and chi0_score["diff"] == pytest.approx(40.0)
    assert claims[3]["score_verdict"] == "inconclusive"  # greedy and average: same scores
    assert all(len(c["score_comparisons"]) > 0 for c in claims.values())
    from chi0.recipe.publish import _verdict_lines

    pooled = pooled_models([_full(out)])
    lines = _verdict_lines(list(claims.values()), success_bound(pooled))
    assert all("at the success floor" in line and "could detect" not in line for line in lines)
    claim7 = next(line for line in lines if "**Claim 7**" in line)
    assert f"by task score: **{claims[7]['score_verdict']}**" in claim7
    varied = pooled_models([_full(_outputs(tmp_path / "varied2", 0, RATES))])
    assert success_bound(varied) is None


def test_an_inconclusive_verdict_quotes_the_range_of_detectable_differences() -> None:
    """The smallest detectable difference alone would oversell a claim whose weakest comparison needs more."""
    from chi0.recipe.publish import _verdict_lines

    claim = {"claim": 1, "text": "merges win", "verdict": "inconclusive",
             "comparisons": [{"metric": "success_rate", "mdd": 1.9}, {"metric": "success_rate", "mdd": 9.2},
                             {"metric": "score", "mdd": 40.0}]}
    (line,) = _verdict_lines([claim])
    assert "about 2–9 points or more" in line
    (same,) = _verdict_lines([{**claim, "comparisons": claim["comparisons"][:1]}])
    assert "about 2 points or more" in same


def test_claim_2_compares_only_strategies_that_choose_weights_on_validation(tmp_path: Path) -> None:
    """The average's weights are fixed (1/n): its OOD and in-domain merges are one model, so that comparison
    is a tie by construction and would keep claim 2 from ever being supported."""
    rates = {**RATES, "ma/in_domain/greedy": 0.1}  # OOD validation picked the better greedy merge
    claims = _by_claim(evaluate_claims(_outputs(tmp_path, 0, rates)))
    assert [c["label"] for c in claims[2]["comparisons"]] == ["SR greedy: OOD > in-domain"]
    assert claims[2]["verdict"] == "supported"


def test_claim_5_pools_the_further_dagger_trials(tmp_path: Path) -> None:
    """The `dagger_trials` step's records join the grid's for claim 5 only, paired by seed; a further trial
    on a seed the grid already ran is refused (it would be counted twice)."""
    outputs = _outputs(tmp_path / "grid", 0, RATES)
    rng = np.random.default_rng(7)
    more, extra = 480, {}
    for name, rate in (("grid/baseline", 0.1), ("dagger/heuristic", 0.0)):
        path = tmp_path / (name.replace("/", "__") + ".more.jsonl")
        append_records(path, [TrialRecord(task="t", variant=name, success=bool(rng.random() < rate), duration_s=10.0,
                                          retries=1, seed=1000 + N + i, score=0.0) for i in range(more)])
        extra[name] = {"records": str(path)}
    pooled = _by_claim(evaluate_claims({**outputs, "dagger_trials": {"trials": more, "models": extra}}))
    alone = _by_claim(evaluate_claims(outputs))
    sr = pooled[5]["comparisons"][0]
    assert sr["n_trials"] == N + more and alone[5]["comparisons"][0]["n_trials"] == N
    from chi0.eval.records import read_records

    base = [r.success for p in (outputs["evaluate"]["models"]["grid/baseline"]["records"], extra["grid/baseline"]["records"])
            for r in read_records(p)]
    assert sr["b"] == pytest.approx(100.0 * np.mean(base), abs=1e-9)
    assert pooled[7]["comparisons"] == alone[7]["comparisons"]  # the grid's claims keep the grid's trials
    path = Path(extra["dagger/heuristic"]["records"])
    append_records(path, [TrialRecord(task="t", variant="dagger/heuristic", success=False, duration_s=1.0, retries=0,
                                      seed=1000, score=0.0)])  # a seed of the grid's
    with pytest.raises(ValueError, match="two trials with seed 1000"):
        evaluate_claims({**outputs, "dagger_trials": {"trials": more, "models": extra}})
