"""The recipe's report: one markdown page with tables, figures and a verdict per claim, plus JSON.

Every number in it is read from the step outputs of this run (nothing is typed in), so the
report can be regenerated from `steps.json` alone.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from chi0.eval.summary import summarise_records
from chi0.recipe.claims import evaluate_claims
from chi0.recipe.config import DAGGER_MODELS, VARIANTS
from chi0.utils import atomic_write_text, write_result
from chi0.utils.figures import metric_bars, pyplot, save_png
from chi0.utils.markdown import markdown_table
from chi0.utils.stats import mean_and_se, trial_table


def _model_table(models: dict[str, Any], names: list[str], label: dict[str, str] | None = None) -> list[str]:
    rows = {(label or {}).get(n, n): models[n] for n in names}
    return trial_table(rows, ("model", "buffer"), {(label or {}).get(n, n): [models[n]["buffer"]] for n in names})


def grid_table(models: dict[str, Any]) -> list[str]:
    """The ablation grid's rows (baseline, each pillar, pairs, full χ0) as a markdown table."""
    return _model_table(models, [f"grid/{v}" for v in VARIANTS], {f"grid/{v}": v for v in VARIANTS})


def _fmt(x: Any, digits: int = 4) -> str:
    if x is None:
        return "—"
    if isinstance(x, float):
        return "inf" if math.isinf(x) else f"{x:.{digits}g}"
    return str(x)


def plot_grid(models: dict[str, Any], path: Path) -> Path:
    """Bar chart of the ablation grid: SR, throughput, retry cost, score with SE error bars."""
    variants = list(VARIANTS)
    colours = ["#999999" if v == "baseline" else "#d62728" if v == "chi0" else "#1f77b4" for v in variants]
    return metric_bars({v: models[f"grid/{v}"] for v in variants}, path,
                       title="χ0 ablation grid (mean ± SE over trials)", colours=colours)


def plot_buffers(cells: list[dict[str, Any]], path: Path) -> Path:
    """Success rate and chunk-boundary jump per buffer, one line per injected delay."""
    plt = pyplot()

    buffers = list(dict.fromkeys(c["buffer"] for c in cells))
    delays = sorted({c["delay"] for c in cells})
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.6))
    width = 0.8 / max(len(delays), 1)
    for j, d in enumerate(delays):
        row = {c["buffer"]: c for c in cells if c["delay"] == d}
        xs = [i + (j - (len(delays) - 1) / 2) * width for i in range(len(buffers))]
        for ax, key in zip(axes, ("success_rate", "boundary_jump")):
            scale = 100.0 if key == "success_rate" else 1.0
            vals = [scale * row[b][key] if b in row and row[b][key] == row[b][key] else 0.0 for b in buffers]
            errs = [scale * (row[b].get(f"{key}_se") or 0.0) if b in row else 0.0 for b in buffers]
            ax.bar(xs, vals, width=width, yerr=errs, capsize=2, label=f"d={d}")
    for ax, title in zip(axes, ("success rate (%)", "jump at chunk boundaries (rad)")):
        ax.set_xticks(range(len(buffers)), buffers, rotation=30, ha="right", fontsize=8)
        ax.set_title(title, fontsize=10)
    axes[0].set_ylim(0, 100)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return save_png(fig, path)


def pooled_models(outputs_by_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """Every evaluated model's figures over the trials of all training seeds (one seed: as run)."""
    first = outputs_by_seed[0]["evaluate"]["models"]
    if len(outputs_by_seed) == 1:
        return first
    return {name: {**spec, **summarise_records([run["evaluate"]["models"][name]["records"]
                                                for run in outputs_by_seed])}
            for name, spec in first.items()}


def pooled_buffer_cells(outputs_by_seed: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The buffers table over every training seed: success, score and retries over all episodes
    (each seed ran the same number), jerk and boundary jump as the mean of the seeds' cell means
    (their per-episode values are not kept), each with its standard error."""
    first = outputs_by_seed[0]["buffers"]["cells"]
    if len(outputs_by_seed) == 1:
        return first
    pooled = []
    for cell in first:
        same = [next(c for c in run["buffers"]["cells"] if c["buffer"] == cell["buffer"] and c["delay"] == cell["delay"])
                for run in outputs_by_seed]
        trials = [t for c in same for t in c.get("trials", [])]
        row: dict[str, Any] = {"buffer": cell["buffer"], "delay": cell["delay"],
                               "episodes": len(trials) or sum(int(c.get("episodes", 0)) for c in same)}
        for key, src in (("success_rate", "success"), ("score", "score"), ("retries", "retries")):
            vals = [float(t[src]) for t in trials if t.get(src) is not None]
            if not vals:  # cells made before per-episode outcomes were kept
                vals = [float(c[key]) for c in same if c.get(key) is not None]
            row[key], row[key + "_se"] = mean_and_se(vals)
        for key in ("mean_abs_jerk", "boundary_jump"):
            row[key], row[key + "_se"] = mean_and_se([float(c[key]) for c in same if c.get(key) == c.get(key)])
        pooled.append(row)
    return pooled


def _fmt_ci(c: dict[str, Any]) -> str:
    def f(x: Any) -> str:
        return "n/a" if x is None else f"{x:+.3g}"

    return f"Δ {f(c['diff'])} [{f(c['low'])}, {f(c['high'])}]"


def _claim_lines(claims: list[dict[str, Any]]) -> list[str]:
    rows = []
    for c in claims:
        ev = "; ".join(f"{x['label']}: {_fmt(x['a'], 3)} vs "
                       f"{_fmt(x['b'], 3)}, {_fmt_ci(x)}, ≥ {_fmt(x['mdd'], 3)} (**{x['status']}**)"
                       for x in c["comparisons"])
        if "loss_verdict" in c:
            ev += f"; by OOD validation loss: {c['loss_verdict']}"
        if "chi0_over_baseline" in c:
            ev += f"; χ0 / baseline success = {_fmt(c['chi0_over_baseline'], 3)}×"
        score = c.get("score_verdict")
        score_ev = ", ".join(f"{_fmt_ci(x)} ({x['status']})" for x in c.get("score_comparisons", []))
        score_cell = f"**{score}**: {score_ev}" if score else "—"
        rows.append([c["claim"], c["text"], f"**{c['verdict']}**", score_cell, ev])
    lines = ["## Claims", "", *markdown_table(["#", "claim", "verdict (success)", "by task score",
                                              "comparisons: A vs B, Δ = A − B [95 % CI], detectable Δ"], rows)]
    lines += ["", "Paired comparisons (trial i of every variant has the same seed: same start, same perturbation "
              "draws). Success: exact McNemar interval on one training seed; score, throughput, retries and "
              "pooled groups: paired bootstrap; several training seeds: hierarchical bootstrap (seeds, then "
              "trials). A comparison *holds* when its 95 % interval excludes 0 in the claimed direction and "
              "*fails* when it excludes 0 the other way; *supported* = all hold, *contradicted* = one fails, "
              "else *inconclusive*. *Detectable Δ*: the difference this run finds with 80 % power. *By task "
              "score*: the same paired trials compared on milestone credit (0–100), the secondary verdict that "
              "still separates variants when few trials of a long task reach full success.", ""]
    return lines


def _per_seed_lines(claims: list[dict[str, Any]], seeds: list[int]) -> list[str]:
    rows = [[c["claim"], x["label"], *(f"{_fmt(p['a'], 3)} vs {_fmt(p['b'], 3)}, {_fmt_ci(p)}" for p in x["per_seed"])]
            for c in claims for x in c["comparisons"] if len(x.get("per_seed") or []) == len(seeds)]
    return ["## Per training seed", "", *markdown_table(["#", "comparison", *(f"seed {s}" for s in seeds)], rows), ""]


def _grid_by_seed(outputs_by_seed: list[dict[str, Any]], seeds: list[int]) -> list[str]:
    def cell(r: dict[str, Any]) -> str:
        return f"{_fmt(r['success_rate']['mean'], 3)} / {_fmt((r.get('average_score') or {}).get('mean'), 3)}"

    rows = [[v, *(cell(run["evaluate"]["models"][f"grid/{v}"]) for run in outputs_by_seed)] for v in VARIANTS]
    return [*markdown_table(["variant", *(f"seed {s}: SR / score" for s in seeds)], rows), ""]


FLOOR_SR = 5.0  # percent: at or below this for every grid variant, success cannot rank them
CEILING_SR = 95.0


def success_bound(models: dict[str, Any]) -> str | None:
    """"floor" when every grid variant succeeds in at most FLOOR_SR % of its trials, "ceiling" when
    every one in at least CEILING_SR %, else None (read off the pooled figures)."""
    rates = [models[f"grid/{v}"]["success_rate"]["mean"] for v in VARIANTS]
    return "floor" if max(rates) <= FLOOR_SR else "ceiling" if min(rates) >= CEILING_SR else None


def _range_lines(models: dict[str, Any]) -> list[str]:
    """Say so when every grid variant sits at the floor (or ceiling) of success: the success
    verdicts are then inconclusive by construction, not for want of an effect, and only the
    score verdicts can speak. Read off the pooled figures, never typed in."""
    bound = success_bound(models)
    if bound is None:
        return []
    rates = [models[f"grid/{v}"]["success_rate"]["mean"] for v in VARIANTS]
    trials = min(int(models[f"grid/{v}"].get("trials") or 0) for v in VARIANTS)
    scores = [(models[f"grid/{v}"].get("average_score") or {}).get("mean") for v in VARIANTS]
    score_text = (f" Mean task score ranges {min(scores):.1f}–{max(scores):.1f} of 100."
                  if all(x is not None for x in scores) else "")
    if bound == "floor":
        return [f"**Success is at the floor.** No grid variant succeeds in more than {max(rates):.1f} % of "
                f"its {trials} trials, so the success comparisons cannot separate the variants on this run; the "
                f"verdicts *by task score* are the ones it can give.{score_text}", ""]
    return [f"**Success is at the ceiling.** Every grid variant succeeds in at least {min(rates):.1f} % "
            f"of its {trials} trials, so the success comparisons cannot separate the variants on this run; "
            f"a harder setting (`--obs pixels`, a longer task, fewer demonstrations) is needed.{score_text}", ""]


def _demo_lines(demos: dict[str, Any], config: dict[str, Any]) -> list[str]:
    """Who demonstrated: the data every pillar starts from (seed 0's collection)."""
    if not demos:
        return []
    kept, tried = demos.get("episodes"), demos.get("attempted", demos.get("episodes"))
    table = demos.get("operators")
    if not table:
        return [f"Demonstrations: {kept} episodes from the flawless scripted expert.", ""]
    per = "; ".join(f"{name} {row['episodes']} episodes, success {100 * row['success_rate']:.0f} %, "
                    f"{row['mean_seconds']:.1f} s" for name, row in table.items())
    return [f"Demonstrations: operators `{config.get('operators')}`, {kept} successful episodes kept of {tried} "
            f"attempted ({per}).", ""]


def write_recipe_report(outputs: dict[str, Any] | list[dict[str, Any]], out_dir: Path, *, config: dict[str, Any],
                        seconds: dict[str, float], seeds: list[int] | None = None) -> dict[str, Any]:
    """Write `report.md`, `report.json` and figures into `out_dir`; return the JSON payload.

    `outputs`: the step outputs of one run, or one per training seed (`seeds`, same order):
    model tables then pool every seed's trials, claims use the hierarchical bootstrap, and
    per-seed figures are shown beside them; the pillars' own tables show the first seed.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = [outputs] if isinstance(outputs, dict) else list(outputs)
    seeds = seeds or [config.get("seed", 0)]
    runs = [{**r, "_config": config} for r in runs]
    outputs = runs[0]
    claims = evaluate_claims(runs)
    models = pooled_models(runs)
    grid_png = plot_grid(models, out_dir / "ablation_grid.png")
    buffer_cells = pooled_buffer_cells(runs)
    buffers_png = plot_buffers(buffer_cells, out_dir / "buffers.png")
    ma = outputs["model_arithmetic"]
    sa = outputs["stage_advantage"]

    many = len(runs) > 1
    seed_text = (f"training seeds {', '.join(map(str, seeds))} (trials pooled; pillar tables show seed {seeds[0]})"
                 if many else f"seed {seeds[0]}")
    lines = ["# χ0 recipe report", "",
             f"Task `{config['task']}`, {config['obs']} observations, {seed_text}; "
             f"{config['trials']} trials per model per seed, injected inference delay {config['latency']} control "
             f"steps, slip probability {config['slip_prob']}. Total time {sum(seconds.values()):.0f} s.", ""]
    lines += _demo_lines(outputs.get("demos", {}), config)
    lines += _range_lines(models)
    lines += _claim_lines(claims)
    if many:
        lines += _per_seed_lines(claims, seeds)
    lines += ["## Ablation grid", "", f"![ablation grid]({grid_png.name})", ""]
    lines += grid_table(models)
    if many:
        lines += ["", *_grid_by_seed(runs, seeds)]
    lines += ["", "## Model Arithmetic", "", f"Validation losses and α of seed {seeds[0]}"
              + (", and the OOD loss over every training seed" if many else "") + ".", ""]
    ma_rows = []
    for name, row in ma["validation"]["ood"].items():
        idr = ma["validation"].get("in_domain", {}).get(name, {})
        alpha = row.get("alpha")
        alpha_s = "—" if alpha is None else "[" + ", ".join(f"{a:.2f}" for a in alpha) + "]"
        cells = [name, _fmt(row["loss"]), _fmt(idr.get("loss")), alpha_s]
        if many:
            m, se = mean_and_se([r["model_arithmetic"]["validation"]["ood"].get(name, {}).get("loss") for r in runs])
            cells.append(f"{_fmt(m)} ± {_fmt(se, 2)}")
        ma_rows.append(cells)
    lines += markdown_table(["strategy", "OOD val loss", "in-domain val loss", "α (OOD)",
                             *(["OOD val loss, mean ± SE over seeds"] if many else [])], ma_rows)
    ma_models = [k for k in models if k.startswith("ma/")]
    lines += ["", *_model_table(models, ma_models)]
    lines += ["", "## Stage Advantage", "", *markdown_table(
        ["estimator", "MSTD ↓", "SFR ↑", "progress ρ ↑", "indicator agreement ↑"],
        ([name, *(f"{_fmt(row[k]['mean'])} ± {_fmt(row[k].get('se'), 2)}"
                  for k in ("mstd", "sfr", "progress_spearman", "indicator_agreement"))]
         for name, row in sa["rows"].items()))]
    lines += ["", f"Plots of the per-episode cumulative value: `{Path(sa['comparison']).parent / 'plots'}`.", ""]
    lines += _model_table(models, ["grid/baseline", "grid/SA", "sa/direct", "sa/value"],
                          {"grid/baseline": "plain BC", "grid/SA": "stage-conditioned",
                           "sa/direct": "direct-conditioned", "sa/value": "value-conditioned"})
    lines += ["", "## Train-Deploy Alignment", "", "Training frames: " + ", ".join(
        f"{k} {v}" for k, v in outputs["tda_data"]["frames"].items()), ""]
    lines += _model_table(models, ["grid/baseline", "dagger/heuristic", "grid/TDA"],
                          {"grid/baseline": "demos only", "dagger/heuristic": "+ heuristic DAgger",
                           "grid/TDA": "+ DAgger + mirror + time-scale"})
    more = outputs.get("dagger_trials", {})
    dagger_pooled = None
    if more.get("trials"):  # claim 5's models on the grid's trials and the further ones, pooled
        dagger_pooled = {name: {**models[name], **summarise_records(
            [r["evaluate"]["models"][name]["records"] for r in runs] + [r["dagger_trials"]["models"][name]["records"]
                                                                       for r in runs])} for name in DAGGER_MODELS}
        last = more["first_seed"] + more["trials"] - 1
        total = dagger_pooled[DAGGER_MODELS[0]]["success_rate"]["n"]
        lines += ["", f"Claim 5's two models on {more['trials']} further paired trials each (seeds {more['first_seed']}–"
                  f"{last}{' of each training seed' if many else ''}), pooled with the grid's: {total} trials per model "
                  "in all.", ""]
        lines += _model_table(dagger_pooled, list(DAGGER_MODELS), {"grid/baseline": "demos only",
                                                                  "dagger/heuristic": "+ heuristic DAgger"})
    pooled_text = " (each training seed's TDA policy; episodes pooled over the seeds)" if many else ""
    lines += ["", f"Buffers with the TDA policy (`{outputs['buffers']['policy']}`){pooled_text}:", "",
              f"![buffers]({buffers_png.name})", ""]

    def pm(c: dict[str, Any], key: str) -> str:
        se = c.get(key + "_se")
        return _fmt(c[key], 3) + ("" if se is None or se != se else f" ± {_fmt(se, 2)}")

    lines += markdown_table(["buffer", "delay", "episodes", "SR", "score", "retries", "mean abs jerk", "boundary jump"],
                            ([c["buffer"], c["delay"], c.get("episodes", "—"),
                              *(pm(c, k) for k in ("success_rate", "score", "retries", "mean_abs_jerk", "boundary_jump"))]
                             for c in buffer_cells))
    lines += ["", "## Time per step", "", *markdown_table(["step", "seconds"], ([k, f"{v:.1f}"] for k, v in seconds.items()))]
    atomic_write_text(out_dir / "report.md", "\n".join(lines) + "\n")
    payload = {"config": config, "seeds": seeds, "claims": claims, "models": models, "buffers": buffer_cells,
               "model_arithmetic": ma["validation"], "stage_advantage": sa["rows"],
               "tda_frames": outputs["tda_data"]["frames"], "seconds": seconds, "dagger_trials": dagger_pooled,
               "figures": [grid_png.name, buffers_png.name]}
    write_result(out_dir / "report.json", "chi0.demo", payload)
    return payload
