"""The recipe's trial step on both backends: identical records, any shard split, failed shards kept."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gym_aloha")

from tests.deploy.conftest import tiny_checkpoint  # noqa: F401  (fixture)

from chi0.eval.records import read_records
from chi0.eval.sim import SimTrialConfig
from chi0.recipe.config import RecipeConfig
from chi0.recipe.trials import run_trial_jobs


def _jobs(ckpt: Path, folder: Path) -> list[tuple[str, Path, SimTrialConfig]]:
    common = dict(task="transfer_cube", latency=2, trials=4, seed=40_000, max_steps=30, request_every=5,
                  perturbations={"slip_prob": 0.05})
    return [(str(ckpt), folder / "smooth.jsonl", SimTrialConfig(buffer="smoothing", variant="smooth", **common)),
            (str(ckpt), folder / "sync.jsonl", SimTrialConfig(buffer="sync", variant="sync", **common))]


def _lines(folder: Path) -> list[list[str]]:
    return [[r.to_json() for r in read_records(folder / f"{n}.jsonl")] for n in ("smooth", "sync")]


@pytest.fixture(scope="module")
def local_records(tmp_path_factory: pytest.TempPathFactory, tiny_checkpoint: Path) -> list[list[str]]:  # noqa: F811
    folder = tmp_path_factory.mktemp("local")
    run_trial_jobs(_jobs(tiny_checkpoint, folder), RecipeConfig(workers=2, trial_shard=2))
    # shards merged and removed; each model keeps one result with its whole config, as an unsharded run
    assert sorted(p.name for p in folder.iterdir()) == ["smooth.jsonl", "smooth.result.json", "sync.jsonl",
                                                        "sync.result.json"]
    assert json.loads((folder / "smooth.result.json").read_text())["config"]["trials"] == 4
    return _lines(folder)


def test_shards_merge_into_one_file_per_model_in_seed_order(local_records) -> None:
    assert [len(x) for x in local_records] == [4, 4]
    assert [[json.loads(line)["seed"] for line in x] for x in local_records] == [[40_000, 40_001, 40_002, 40_003]] * 2
    assert local_records[0] != local_records[1]  # the buffers do differ


def test_records_do_not_depend_on_the_shard_split(local_records, tmp_path: Path,
                                                  tiny_checkpoint: Path) -> None:  # noqa: F811
    run_trial_jobs(_jobs(tiny_checkpoint, tmp_path), RecipeConfig(workers=1, trial_shard=10))
    assert _lines(tmp_path) == local_records


def test_ray_gives_the_same_records(local_records, tmp_path: Path, tiny_checkpoint: Path) -> None:  # noqa: F811
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}})
    try:
        run_trial_jobs(_jobs(tiny_checkpoint, tmp_path), RecipeConfig(workers=2, trial_shard=2, backend="ray"))
    finally:
        ray.shutdown()
    assert _lines(tmp_path) == local_records


def test_a_shard_that_fails_twice_is_recorded_as_failed_trials(tmp_path: Path) -> None:
    jobs = [(str(tmp_path / "no_such_checkpoint"), tmp_path / "m.jsonl",
             SimTrialConfig(trials=3, seed=7, variant="broken", max_steps=10))]
    run_trial_jobs(jobs, RecipeConfig(workers=1, trial_shard=2))
    records = read_records(tmp_path / "m.jsonl")
    assert [r.seed for r in records] == [7, 8, 9]  # every trial stays in the denominator
    assert not any(r.success for r in records)
    assert all(r.extra["failed_run"] and "no_such_checkpoint" in r.extra["error"] for r in records)
