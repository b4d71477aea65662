"""Rollout media of a finished `chi0 demo --quick` run: one clip per grid variant and kind, re-run from
the recorded seed, checked against the record."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from chi0.eval.records import append_records, read_records
from chi0.recipe.config import VARIANTS
from chi0.recipe.media import CLIP_SIZE, grid_examples, render_examples

pytestmark = [pytest.mark.slow, pytest.mark.sim]


@pytest.fixture(scope="module")
def media(quick_run: tuple[Path, dict], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("media")
    return out, render_examples(quick_run[0], out)


def test_every_grid_variant_gets_its_examples_or_says_it_has_none(media, quick_run) -> None:
    out, payload = media
    assert [(e["variant"], e["kind"]) for e in payload["examples"]] == [
        (f"grid/{v}", k) for v in VARIANTS for k in ("success", "failure")]
    assert json.loads((out / "media.json").read_text())["examples"] == payload["examples"]
    for ex in payload["examples"]:
        records = read_records(quick_run[1]["models"][ex["variant"]]["records"])
        wanted = sorted(r.seed for r in records if r.success == (ex["kind"] == "success"))
        assert ex["seed"] == (wanted[0] if wanted else None)  # the lowest matching seed, or none
        assert (ex["path"] is None) == (ex["seed"] is None)


def test_clips_are_small_gifs_of_the_recorded_trial(media) -> None:
    _out, payload = media
    rendered = [e for e in payload["examples"] if e["path"]]
    assert rendered, "a quick run has a failure somewhere"
    for ex in rendered:
        assert ex["matches"] is True, ex  # trials are deterministic per seed: the re-run is the record
        assert ex["success"] == (ex["kind"] == "success")
        with Image.open(ex["path"]) as im:
            assert im.format == "GIF" and im.size == (CLIP_SIZE[1], CLIP_SIZE[0])  # W×H, large enough to read
            assert im.n_frames == 1 + ex["steps"] // 4  # the reset, then every 4th tick
            im.seek(im.n_frames // 2)
            assert np.asarray(im.convert("RGB")).std() > 5  # a rendered scene, not a blank frame
        assert ex["bytes"] < 1_000_000
    assert not (_out / ".rerun").exists()


def test_a_rerun_that_disagrees_with_its_record_is_flagged(quick_run, tmp_path: Path) -> None:
    run, payload = quick_run
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("*.safetensors", "data", "videos"))
    steps = (copy / "steps.json").read_text().replace(str(run) + "/evaluate/", str(copy) + "/evaluate/")
    (copy / "steps.json").write_text(steps)
    records_file = copy / "evaluate" / Path(payload["models"]["grid/baseline"]["records"]).name
    records = read_records(records_file)
    first = records[0]
    first.success = not first.success  # what the simulator did not do
    records_file.unlink()
    append_records(records_file, records)
    kind = "success" if first.success else "failure"
    assert [e["seed"] for e in grid_examples(copy, (kind,)) if e["variant"] == "grid/baseline"] == [first.seed]
    result = render_examples(copy, tmp_path / "media", per_variant=(kind,))
    row = next(e for e in result["examples"] if e["variant"] == "grid/baseline")
    assert row["seed"] == first.seed and row["matches"] is False
    assert "mismatched=" in result["summary"] and "mismatched=0" not in result["summary"]


def test_a_training_seed_still_running_is_skipped_but_the_first_must_be_done(quick_run, tmp_path: Path) -> None:
    run, _ = quick_run
    multi = tmp_path / "multi"
    (multi / "seed_0").mkdir(parents=True)
    shutil.copyfile(run / "steps.json", multi / "seed_0" / "steps.json")  # its records paths point into `run`
    (multi / "seed_1").mkdir()
    (multi / "seed_1" / "steps.json").write_text('{"pretrain": {"fingerprint": "x", "outputs": {}}}')
    picked = grid_examples(multi)
    assert [e["seed"] for e in picked] == [e["seed"] for e in grid_examples(run)]  # seed 0's trials
    assert {e.get("training_seed") for e in picked if e["seed"] is not None} <= {0}
    shutil.copyfile(multi / "seed_1" / "steps.json", multi / "seed_0" / "steps.json")
    with pytest.raises(ValueError, match="no finished 'evaluate' step"):
        grid_examples(multi)


def test_not_a_run_folder_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="steps.json"):
        grid_examples(tmp_path)
    with pytest.raises(ValueError, match="per_variant"):
        grid_examples(tmp_path, ("best",))


def test_published_page_embeds_every_rendered_clip(media, quick_run, tmp_path: Path) -> None:
    from chi0.cli.main import main

    media_dir, payload = media
    page = tmp_path / "docs" / "results.md"
    assert main(["demo", "publish", str(quick_run[0]), "--out", str(page), "--command", "chi0 demo --quick",
                 "--media", str(media_dir)]) == 0
    text = page.read_text()
    rendered = [ex for ex in payload["examples"] if ex["path"]]
    assert rendered
    for ex in rendered:
        link = f"{page.stem}/{Path(ex['path']).name}"
        assert f"]({link})" in text and (page.parent / link).is_file()
    missing = [ex for ex in payload["examples"] if not ex["path"]]
    assert text.count("— (no such trial)") == len(missing)
