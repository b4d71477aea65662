"""`chi0 demo --quick` end to end: every step runs, the report is complete, and its numbers are the run's."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from chi0.eval.metrics import success_rate
from chi0.eval.records import read_records
from chi0.recipe.claims import CLAIMS
from chi0.recipe.config import VARIANTS, RecipeConfig
from chi0.recipe.pipeline import STEP_FUNCTIONS

pytestmark = [pytest.mark.slow, pytest.mark.sim]


def test_report_has_every_claim_and_grid_variant(quick_run: tuple[Path, dict]) -> None:
    out, _payload = quick_run
    on_disk = json.loads((out / "report.json").read_text())
    assert on_disk["job"] == "chi0.demo"
    assert [c["claim"] for c in on_disk["claims"]] == sorted(CLAIMS)
    assert {c["verdict"] for c in on_disk["claims"]} <= {"supported", "contradicted", "inconclusive"}
    for variant in VARIANTS:
        assert f"grid/{variant}" in on_disk["models"]
    for name in ("ablation_grid.png", "buffers.png", "report.md"):
        assert (out / name).stat().st_size > 0
    md = (out / "report.md").read_text()
    for c in on_disk["claims"]:
        assert f"**{c['verdict']}**" in md
    assert set(json.loads((out / "steps.json").read_text())) == set(STEP_FUNCTIONS)


def test_every_success_rate_is_recomputed_from_the_trial_records(quick_run: tuple[Path, dict]) -> None:
    _, payload = quick_run
    cfg = RecipeConfig.quick()
    for name, model in payload["models"].items():
        records = read_records(model["records"])
        assert len(records) == cfg.trials, name
        expected = success_rate([r.success for r in records])
        assert math.isclose(model["success_rate"]["mean"], expected.mean), name
        assert model["checkpoint"] and Path(model["checkpoint"], "model.safetensors").is_file(), name


def test_claim_5_runs_on_the_grid_trials_and_the_further_ones(quick_run: tuple[Path, dict]) -> None:
    """`dagger_trials` above `trials`: the step runs the difference on the seeds after the grid's, and only
    claim 5 counts them."""
    out, payload = quick_run
    cfg = RecipeConfig.quick()
    step = json.loads((out / "steps.json").read_text())["dagger_trials"]["outputs"]
    assert step["trials"] == cfg.dagger_trials - cfg.trials
    for name, model in step["models"].items():
        seeds = [r.seed for r in read_records(model["records"])]
        grid = [r.seed for r in read_records(payload["models"][name]["records"])]
        assert len(seeds) == step["trials"] and min(seeds) == max(grid) + 1, name
    claims = {c["claim"]: c for c in payload["claims"]}
    assert {c["n_trials"] for c in claims[5]["comparisons"]} == {cfg.dagger_trials}
    assert {c["n_trials"] for c in claims[7]["comparisons"]} == {cfg.trials}
    assert f"{cfg.dagger_trials} trials per model in all" in (out / "report.md").read_text()


def test_grid_deploys_tda_variants_with_smoothing_and_sa_with_positive(quick_run: tuple[Path, dict]) -> None:
    _, payload = quick_run
    for variant, pillars in VARIANTS.items():
        model = payload["models"][f"grid/{variant}"]
        assert (model["buffer"] == "smoothing+rtc") == ("TDA" in pillars)
        assert (model["indicator"] == "positive") == ("SA" in pillars)
        records = read_records(model["records"])
        assert all(r.extra["latency"] == RecipeConfig.quick().latency for r in records)


def test_rerun_resumes_without_redoing_steps(quick_run: tuple[Path, dict], capsys) -> None:
    from chi0.recipe.demo import run_demo

    out, payload = quick_run
    before = (out / "steps.json").read_text()
    again = run_demo(out, RecipeConfig.quick())
    printed = capsys.readouterr().out
    assert printed.count("already done, reusing") == len(STEP_FUNCTIONS)
    assert (out / "steps.json").read_text() == before
    assert json.dumps(again["claims"]) == json.dumps(payload["claims"])  # NaN-safe comparison


def test_published_page_carries_the_command_verdicts_and_its_own_figures(quick_run: tuple[Path, dict],
                                                                       tmp_path: Path) -> None:
    from chi0.recipe.publish import publish_results

    out, payload = quick_run
    page = publish_results(out, tmp_path / "docs" / "results.md", command="chi0 demo --quick")
    text = page.read_text()
    assert "`chi0 demo --quick`" in text
    for claim in payload["claims"]:
        assert f"**Claim {claim['claim']}**" in text and f"**{claim['verdict']}**" in text
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text)
    assert links and all((page.parent / link).is_file() for link in links)  # figures copied beside the page
    assert all(not link.startswith(str(out)) for link in links)  # never pointing into the run folder
    assert str(out) in (out / "report.md").read_text() and str(out) not in text  # nor naming this machine's paths
    named = publish_results(out, tmp_path / "named.md", command="chi0 demo --quick --out runs/q").read_text()
    assert "`runs/q/" in named and str(out) not in named  # the run folder as the quoted command names it


def test_a_second_runs_section_is_added_replaced_and_kept(quick_run: tuple[Path, dict], tmp_path: Path) -> None:
    """`--section`: the towel profile's headline beside the paper run's page, surviving a republish."""
    from chi0.recipe.publish import publish_results, publish_section

    out, _ = quick_run
    page = tmp_path / "docs" / "results.md"
    with pytest.raises(FileNotFoundError, match="publish the main run first"):
        publish_section(out, page, name="towel", title="Garment", command="chi0 demo --profile towel")
    publish_results(out, page, command="chi0 demo --quick")
    (page.parent / "results" / "ablation_grid.png").write_bytes(b"the main run's chart")
    publish_section(out, page, name="towel", title="Garment", command="chi0 demo --profile towel", notes="First.")
    publish_section(out, page, name="towel", title="Garment", command="chi0 demo --profile towel", notes="Second.")
    text = page.read_text()
    assert text.count("## Garment") == 1 and "Second." in text and "First." not in text  # replaced, not added
    assert "`chi0 demo --profile towel`" in text and "| baseline |" in text.split("## Garment")[1]
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text.split("## Garment")[1])
    assert links == ["results/towel_ablation_grid.png"] and (page.parent / links[0]).is_file()
    assert (page.parent / "results" / "ablation_grid.png").read_bytes() == b"the main run's chart"  # untouched
    publish_results(out, page, command="chi0 demo --quick")  # the main run republished: the section stays
    again = page.read_text()
    assert again.count("## Garment") == 1 and "Second." in again and again.startswith("# χ0 on the simulated")


def test_publish_refuses_an_unfinished_run(tmp_path: Path) -> None:
    from chi0.recipe.publish import publish_results

    (tmp_path / "run").mkdir()
    with pytest.raises(FileNotFoundError, match="no finished report"):
        publish_results(tmp_path / "run", tmp_path / "results.md", command="chi0 demo")
    assert not (tmp_path / "results.md").exists()
