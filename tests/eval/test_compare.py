"""Paired comparisons: exact McNemar and bootstrap intervals, hierarchical seeds, verdicts on toy cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from chi0.eval.compare import (
    PairedSample,
    claim_verdict,
    compare_estimates,
    compare_paired,
    compare_records,
    exact_success_interval,
    interval_status,
    pair_records,
)
from chi0.eval.records import TrialRecord


def _recs(successes, *, seeds=None, durations=None, scores=None, retries=None, variant="v"):
    n = len(successes)
    seeds = list(range(n)) if seeds is None else seeds
    return [TrialRecord(task="t", variant=variant, success=bool(s), duration_s=float((durations or [10.0] * n)[i]),
                        retries=int((retries or [0] * n)[i]), seed=seeds[i],
                        score=None if scores is None else float(scores[i])) for i, s in enumerate(successes)]


def test_exact_interval_agrees_with_the_exact_mcnemar_test() -> None:
    rng = np.random.default_rng(3)
    for _ in range(40):
        n = int(rng.integers(5, 80))
        a = rng.random(n) < rng.random()
        b = rng.random(n) < rng.random()
        diff, low, high = exact_success_interval(a, b)
        wins, losses = int(np.sum(a & ~b)), int(np.sum(~a & b))
        assert diff == pytest.approx(100.0 * (wins - losses) / n)
        assert low - 1e-9 <= diff <= high + 1e-9
        if wins + losses == 0:
            assert low == high == 0.0
            continue
        # each one-sided exact binomial test at 2.5 % rejects exactly when the interval excludes 0
        p_hi = stats.binomtest(wins, wins + losses, 0.5, alternative="greater").pvalue
        p_lo = stats.binomtest(wins, wins + losses, 0.5, alternative="less").pvalue
        assert (low > 0) == (p_hi < 0.025)
        assert (high < 0) == (p_lo < 0.025)


def test_pairing_detects_what_unpaired_noise_hides() -> None:
    # B succeeds on 30 of 60 trials; A succeeds on those and on 12 more: every discordant pair favours A.
    b = np.zeros(60, bool)
    b[:30] = True
    a = b.copy()
    a[30:42] = True
    diff, low, high = exact_success_interval(a, b)
    assert diff == pytest.approx(20.0)
    assert low > 0
    # the old one-standard-error rule's unpaired 95 % interval would straddle more widely
    se = math.hypot(np.std(a * 100.0, ddof=1) / math.sqrt(60), np.std(b * 100.0, ddof=1) / math.sqrt(60))
    assert high - low < 2 * 1.96 * se


@pytest.mark.parametrize(("a_rate", "b_rate", "claimed", "expected"), [
    (0.9, 0.2, "greater", "holds"),
    (0.2, 0.9, "greater", "fails"),
    (0.5, 0.5, "greater", "inconclusive"),
    (0.2, 0.9, "less", "holds"),
])
def test_success_verdict_on_known_cases(a_rate: float, b_rate: float, claimed: str, expected: str) -> None:
    rng = np.random.default_rng(0)
    u = rng.random(100)  # common random numbers: paired trials
    a = _recs(u < a_rate)
    b = _recs(u < b_rate)
    comp = compare_records("A vs B", "success_rate", [a], [b], claimed=claimed)
    assert comp.method == "exact McNemar"
    assert comp.status == expected
    assert comp.n_trials == 100


def test_bootstrap_interval_for_score_covers_the_true_difference() -> None:
    rng = np.random.default_rng(1)
    base = rng.uniform(20, 80, 200)  # trial difficulty shared by both variants
    a = np.clip(base + 5 + rng.normal(0, 3, 200), 0, 100)
    b = np.clip(base + rng.normal(0, 3, 200), 0, 100)
    comp = compare_paired("score", "average_score", [PairedSample(a, b)])
    assert comp.method == "paired bootstrap"
    assert comp.low < 5 < comp.high
    assert comp.status == "holds"
    assert 0 < comp.mdd < 5


def test_throughput_is_a_ratio_of_sums_on_paired_trials() -> None:
    succ_a = [True] * 30 + [False] * 10
    succ_b = [True] * 30 + [False] * 10
    a = _recs(succ_a, durations=[10.0] * 40)
    b = _recs(succ_b, durations=[20.0] * 40)
    comp = compare_records("tp", "throughput", [a], [b])
    assert comp.a == pytest.approx(3600 * 30 / 400)
    assert comp.b == pytest.approx(3600 * 30 / 800)
    assert comp.status == "holds"


def test_retry_cost_claims_lower_by_default_and_can_be_claimed_higher() -> None:
    a = _recs([True] * 50, retries=[2] * 25 + [3] * 25)
    b = _recs([True] * 50, retries=[0] * 25 + [1] * 25)
    assert compare_records("retries", "retry_cost", [a], [b]).status == "fails"
    assert compare_records("retries", "retry_cost", [a], [b], claimed="greater").status == "holds"


def test_hierarchical_bootstrap_widens_with_seed_to_seed_variation() -> None:
    rng = np.random.default_rng(2)
    n = 200

    def seed_sample(effect: float) -> PairedSample:
        base = rng.uniform(20, 80, n)
        return PairedSample(base + effect + rng.normal(0, 2, n), base + rng.normal(0, 2, n))

    steady = [seed_sample(4.0), seed_sample(4.0), seed_sample(4.0)]
    erratic = [seed_sample(12.0), seed_sample(-4.0), seed_sample(4.0)]
    c_steady = compare_paired("steady", "average_score", steady)
    c_erratic = compare_paired("erratic", "average_score", erratic)
    assert c_steady.method.startswith("hierarchical")
    assert c_steady.status == "holds"
    # same mean effect, but one seed goes the other way: the interval must cover seed variation
    assert c_erratic.high - c_erratic.low > 3 * (c_steady.high - c_steady.low)
    assert c_erratic.status == "inconclusive"
    assert [round(s["diff"]) for s in c_erratic.per_seed] == [12, -4, 4]
    assert all(s["low"] < s["diff"] < s["high"] for s in c_erratic.per_seed)


def test_success_over_several_seeds_uses_the_hierarchical_bootstrap() -> None:
    rng = np.random.default_rng(4)
    seeds_a, seeds_b = [], []
    for s in range(3):
        u = rng.random(80)
        seeds_a.append(_recs(u < 0.8, seeds=list(range(1000 * s, 1000 * s + 80))))
        seeds_b.append(_recs(u < 0.3, seeds=list(range(1000 * s, 1000 * s + 80))))
    comp = compare_records("SR", "success_rate", seeds_a, seeds_b)
    assert comp.n_seeds == 3 and comp.n_trials == 240
    assert comp.method.startswith("hierarchical")
    assert comp.status == "holds"
    assert len(comp.per_seed) == 3


def test_intervals_are_reproducible() -> None:
    rng = np.random.default_rng(5)
    s = PairedSample(rng.normal(size=50), rng.normal(size=50))
    assert compare_paired("x", "average_score", [s]).to_dict() == compare_paired("x", "average_score", [s]).to_dict()


def test_smallest_detectable_difference_shrinks_with_more_trials() -> None:
    rng = np.random.default_rng(6)

    def mdd(n: int) -> float:
        u = rng.random(n)
        return compare_records("SR", "success_rate", [_recs(u < 0.5)], [_recs(rng.random(n) < 0.5)]).mdd

    assert mdd(400) < mdd(50) / 2


def test_identical_variants_report_the_resolution_as_detectable() -> None:
    recs = _recs([True, False] * 10)
    comp = compare_records("same", "success_rate", [recs], [recs])
    assert comp.diff == 0 and comp.low == 0 and comp.high == 0
    assert comp.status == "inconclusive"
    assert comp.mdd == pytest.approx((stats.norm.ppf(0.975) + stats.norm.ppf(0.8)) * 100 / 20)


def test_claim_verdicts() -> None:
    assert interval_status(1, 2) == "holds"
    assert interval_status(-2, -1) == "fails"
    assert interval_status(-1, 1) == "inconclusive"
    assert interval_status(-2, -1, "less") == "holds"
    assert claim_verdict([{"status": "holds"}, {"status": "holds"}]) == "supported"
    assert claim_verdict([{"status": "holds"}, {"status": "fails"}]) == "contradicted"
    assert claim_verdict([{"status": "holds"}, {"status": "inconclusive"}]) == "inconclusive"
    assert claim_verdict([]) == "inconclusive"


def test_independent_estimates_give_a_normal_interval() -> None:
    comp = compare_estimates("MSTD", "mstd", (1.0, 0.1), (2.0, 0.1), claimed="less")
    assert comp.high == pytest.approx(-1.0 + 1.959964 * math.hypot(0.1, 0.1), rel=1e-5)
    assert comp.status == "holds"


def test_unpaired_records_are_rejected_with_the_seeds_named() -> None:
    with pytest.raises(ValueError, match=r"seeds only in A \[2\], only in B \[5\]"):
        pair_records(_recs([True, True, False], seeds=[0, 1, 2]), _recs([True, True, False], seeds=[0, 1, 5]),
                     where="SR x > y")
    with pytest.raises(ValueError, match="no seed"):
        pair_records(_recs([True], seeds=[None]), _recs([True]))


def test_eval_compare_cli_prints_paired_intervals(tmp_path, capsys) -> None:
    from chi0.cli.main import main
    from chi0.eval.records import append_records

    u = np.random.default_rng(8).random(80)
    append_records(tmp_path / "r.jsonl", _recs(u < 0.8, variant="chi0", scores=list(100 * (u < 0.8)))
                   + _recs(u < 0.2, variant="baseline", scores=list(100 * (u < 0.2))))
    assert main(["eval", "compare", str(tmp_path / "r.jsonl"), "--a", "chi0", "--b", "baseline"]) == 0
    out = capsys.readouterr().out
    a, b = 100 * np.mean(u < 0.8), 100 * np.mean(u < 0.2)
    assert f"chi0 vs baseline: success_rate: {a:.3g} vs {b:.3g}, Δ {a - b:.3g} [" in out
    assert "(holds)" in out and "paired over 80 trial seeds" in out
    assert main(["eval", "compare", str(tmp_path / "r.jsonl"), "--a", "chi0", "--b", "nope"]) == 1
    assert "variants present: baseline, chi0" in capsys.readouterr().err


def test_an_unknown_standard_error_is_inconclusive() -> None:
    comp = compare_estimates("MSTD", "mstd", (1.0, math.nan), (2.0, 0.1), claimed="less")
    assert comp.status == "inconclusive"


def test_unscored_pairs_are_left_out_of_the_score() -> None:
    a = _recs([True] * 4, scores=[100, 100, 100, 100])
    b = _recs([False] * 4, scores=[0, 0, 0, 0])
    b[0].score = None
    comp = compare_records("score", "average_score", [a], [b])
    assert comp.n_trials == 3
    with pytest.raises(ValueError, match="no paired trials with a score"):
        compare_records("score", "average_score", [_recs([True])], [_recs([True])])
