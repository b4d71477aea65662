"""The paper's seven claims, each checked against this run's numbers.

A comparison "holds" when the difference has the claimed sign and exceeds the combined
standard error, "fails" when it has the opposite sign beyond that error, and is "within
noise" otherwise. A claim is *supported* when every comparison holds, *contradicted* when
any fails, and *inconclusive* otherwise — small simulated runs are often inconclusive,
and the report says so rather than rounding noise into a verdict.
"""

from __future__ import annotations

import math
from typing import Any

from chi0.recipe.config import VARIANTS

CLAIMS = {
    1: "Every merge beats the single best candidate and the full-data model",
    2: "OOD validation beats in-domain validation for choosing merge weights",
    3: "Greedy is the best merge strategy",
    4: "Stage advantage is more stable (lower MSTD, higher SFR) than the value baseline, and its policy is better",
    5: "Heuristic DAgger raises success, at a higher retry cost",
    6: "Smoothing beats temporal ensembling and RTC; smoothing + RTC is best",
    7: "Performance grows as pillars are added; full χ0 is far above the baseline (paper: ~2.5× success)",
}


def _est(metric: dict[str, Any]) -> tuple[float, float]:
    mean = metric.get("mean")
    se = metric.get("se")
    mean = float("nan") if mean is None else float(mean)
    se = 0.0 if se is None or not math.isfinite(float(se)) else float(se)
    return mean, se


def compare(label: str, a: tuple[float, float], b: tuple[float, float], *, higher_is_better: bool = True) -> dict:
    """Is `a` better than `b`? Both are (mean, standard error)."""
    diff = (a[0] - b[0]) if higher_is_better else (b[0] - a[0])
    noise = math.hypot(a[1], b[1])
    if not (math.isfinite(a[0]) and math.isfinite(b[0])):
        status = "within noise"
    elif diff > noise and diff > 0:
        status = "holds"
    elif diff < -noise and diff < 0:
        status = "fails"
    else:
        status = "within noise"
    return {"comparison": label, "a": a[0], "a_se": a[1], "b": b[0], "b_se": b[1], "status": status}


def verdict(comparisons: list[dict[str, Any]]) -> str:
    statuses = [c["status"] for c in comparisons]
    if not statuses:
        return "inconclusive"
    if all(s == "holds" for s in statuses):
        return "supported"
    if any(s == "fails" for s in statuses):
        return "contradicted"
    return "inconclusive"


def _sr(models: dict[str, Any], name: str) -> tuple[float, float]:
    return _est(models[name]["success_rate"])


def evaluate_claims(outputs: dict[str, Any]) -> list[dict[str, Any]]:
    """Every claim with its comparisons and verdict, from the recipe's step outputs."""
    models = outputs["evaluate"]["models"]
    ma_val = outputs["model_arithmetic"]["validation"]
    strategies = [k for k in ma_val["ood"] if k not in ("single_best", "full_data")]
    claims: list[dict[str, Any]] = []

    def add(n: int, comps: list[dict[str, Any]], **extra: Any) -> None:
        claims.append({"claim": n, "text": CLAIMS[n], "verdict": verdict(comps), "comparisons": comps, **extra})

    # 1: success in simulation, and OOD validation loss (lower is better)
    comps = []
    for st in strategies:
        m = f"ma/ood/{st}"
        for ref in ("ma/single_best", "ma/full_data"):
            comps.append(compare(f"SR {st} > {ref.split('/')[-1]}", _sr(models, m), _sr(models, ref)))
    loss_comps = []
    for st in strategies:
        for ref in ("single_best", "full_data"):
            if ref in ma_val["ood"]:
                loss_comps.append(compare(f"OOD loss {st} < {ref}", (ma_val["ood"][st]["loss"], 0.0),
                                          (ma_val["ood"][ref]["loss"], 0.0), higher_is_better=False))
    add(1, comps, loss_comparisons=loss_comps, loss_verdict=verdict(loss_comps))

    # 2: the same strategy chosen on OOD vs in-domain validation
    comps = [compare(f"SR {st}: OOD > in-domain", _sr(models, f"ma/ood/{st}"), _sr(models, f"ma/in_domain/{st}"))
             for st in strategies if f"ma/in_domain/{st}" in models]
    add(2, comps)

    # 3: greedy vs every other strategy (OOD validation)
    if "greedy" in strategies:
        comps = [compare(f"SR greedy > {st}", _sr(models, "ma/ood/greedy"), _sr(models, f"ma/ood/{st}"))
                 for st in strategies if st != "greedy"]
    else:
        comps = []
    add(3, comps)

    # 4: estimator stability + policy quality
    rows = outputs["stage_advantage"]["rows"]
    comps = []
    if "stage" in rows and "value" in rows:
        comps.append(compare("MSTD stage < value", _est(rows["stage"]["mstd"] | {"se": rows["stage"]["mstd"]["sem"]}),
                             _est(rows["value"]["mstd"] | {"se": rows["value"]["mstd"]["sem"]}),
                             higher_is_better=False))
        comps.append(compare("SFR stage > value", _est(rows["stage"]["sfr"] | {"se": rows["stage"]["sfr"]["sem"]}),
                             _est(rows["value"]["sfr"] | {"se": rows["value"]["sfr"]["sem"]})))
    comps.append(compare("SR stage-conditioned policy > value-conditioned", _sr(models, "grid/SA"),
                         _sr(models, "sa/value")))
    add(4, comps)

    # 5: heuristic DAgger vs demonstrations only
    comps = [compare("SR +heuristic DAgger > demos only", _sr(models, "dagger/heuristic"), _sr(models, "grid/baseline")),
             compare("retries +heuristic DAgger > demos only", _est(models["dagger/heuristic"]["retry_cost"]),
                     _est(models["grid/baseline"]["retry_cost"]))]
    add(5, comps)

    # 6: buffers at the recipe's injected delay (success rate in [0, 1] there)
    cells = outputs["buffers"]["cells"]
    delay = outputs.get("_config", {}).get("latency")
    at = {c["buffer"]: c for c in cells if delay is None or c["delay"] == delay} or {c["buffer"]: c for c in cells}

    def cell_sr(b: str) -> tuple[float, float]:
        c = at[b]  # an undefined SE (one episode: NaN in memory, null on disk) counts as 0, as in _est
        return _est({"mean": c["success_rate"], "se": c.get("success_rate_se")})

    comps = []
    if {"smoothing", "temporal_ensembling", "rtc", "smoothing+rtc"} <= set(at):
        comps += [compare("SR smoothing > temporal_ensembling", cell_sr("smoothing"), cell_sr("temporal_ensembling")),
                  compare("SR smoothing > rtc", cell_sr("smoothing"), cell_sr("rtc"))]
        comps += [compare(f"SR smoothing+rtc > {b}", cell_sr("smoothing+rtc"), cell_sr(b))
                  for b in at if b != "smoothing+rtc"]
    add(6, comps, delay=delay)

    # 7: mean success by number of pillars; χ0 vs baseline
    by_count: dict[int, list[tuple[float, float]]] = {}
    for variant, pillars in VARIANTS.items():
        by_count.setdefault(len(pillars), []).append(_sr(models, f"grid/{variant}"))

    def pooled(vals: list[tuple[float, float]]) -> tuple[float, float]:
        mean = sum(v[0] for v in vals) / len(vals)
        se = math.sqrt(sum(v[1] ** 2 for v in vals)) / len(vals)
        return mean, se

    comps = [compare(f"mean SR with {k + 1} pillar(s) > with {k}", pooled(by_count[k + 1]), pooled(by_count[k]))
             for k in sorted(by_count)[:-1]]
    base, full = _sr(models, "grid/baseline"), _sr(models, "grid/chi0")
    comps.append(compare("SR χ0 > baseline", full, base))
    ratio = full[0] / base[0] if base[0] > 0 else float("inf") if full[0] > 0 else float("nan")
    add(7, comps, chi0_over_baseline=ratio)
    return claims
