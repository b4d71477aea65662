"""Training seeds that share one pretraining: it runs once, every seed fine-tunes the same base, and a
resumed run reuses it. The recipe's steps are replaced by cheap ones that record what they were given —
what is under test is how `run_seeds` wires the seeds, not what the steps compute."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from chi0.recipe import pipeline
from chi0.recipe.config import RecipeConfig
from chi0.recipe.demo import SHARED_PRETRAIN, reused_steps, run_seeds


@pytest.fixture
def calls(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, int, Path]]:
    log: list[tuple[str, int, Path]] = []
    for name in pipeline.STEP_FUNCTIONS:
        def make(cfg: RecipeConfig, name: str = name) -> Any:
            def run(folder: Path, prev: dict[str, Any]) -> dict[str, Any]:
                log.append((name, cfg.seed, folder))
                if name == "pretrain":
                    return {"base": str(folder / "base"), "seed": cfg.seed}
                return {"base_seen": prev["pretrain"]["base"]} if "pretrain" in prev else {}
            return run
        monkeypatch.setitem(pipeline.STEP_FUNCTIONS, name, make)
    return log


def test_seeds_share_one_pretraining_made_with_the_first_seed(tmp_path: Path, calls: list) -> None:
    cfg = RecipeConfig.quick(seeds=(3, 4, 5), share_pretrain=True)
    heard: list[str] = []
    outputs, _ = run_seeds(tmp_path, cfg, on_done=lambda name, sec: heard.append(name))
    pretrains = [c for c in calls if c[0] == "pretrain"]
    assert [(seed, folder.parent) for _, seed, folder in pretrains] == [(3, tmp_path / SHARED_PRETRAIN)]
    base = str(tmp_path / SHARED_PRETRAIN / "pretrain" / "base")
    assert [o["pretrain"]["base"] for o in outputs] == [base] * 3
    assert all(o["model_arithmetic"]["base_seen"] == base for o in outputs)  # the fine-tunes start from it
    assert heard.count("pretrain") == 1 and heard.count("demos") == 3  # the ETA hears of it once

    calls.clear()
    run_seeds(tmp_path, cfg)  # resumed: nothing runs again
    assert calls == []


def test_without_sharing_every_seed_pretrains_its_own(tmp_path: Path, calls: list) -> None:
    outputs, _ = run_seeds(tmp_path, RecipeConfig.quick(seeds=(0, 1)))
    assert sorted(seed for name, seed, _ in calls if name == "pretrain") == [0, 1]
    assert outputs[0]["pretrain"]["base"] != outputs[1]["pretrain"]["base"]
    assert not (tmp_path / SHARED_PRETRAIN).exists()


def test_a_resumed_run_knows_what_it_reuses(tmp_path: Path, calls: list) -> None:
    """What the ETA counts as done before the first step; more buffer trials redo the buffers alone."""
    cfg = RecipeConfig.quick(seeds=(3, 4), share_pretrain=True)
    assert reused_steps(tmp_path, cfg) == []
    run_seeds(tmp_path, cfg)
    per_seed = [n for n in pipeline.STEP_FUNCTIONS if n != "pretrain"]
    assert reused_steps(tmp_path, cfg) == ["pretrain"] + per_seed * 2
    more = cfg.replace(buffer_trials=cfg.buffer_trials + 1)
    assert reused_steps(tmp_path, more) == ["pretrain"] + [n for n in per_seed if n != "buffers"] * 2
    calls.clear()
    run_seeds(tmp_path, more)
    assert [c[0] for c in calls] == ["buffers", "buffers"]
