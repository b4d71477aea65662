"""Results do not depend on the backend: `chi0 eval sim` trial shards and `chi0 sim collect` episodes
on the local pool and on a local Ray instance (`ray.init(num_cpus=2)`) give identical output."""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow.parquet as pq
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gym_aloha")

from tests.deploy.conftest import tiny_checkpoint  # noqa: F401  (fixture)

from chi0.cli.main import main
from chi0.eval.records import read_records


@pytest.fixture(scope="module")
def local_ray():
    ray = pytest.importorskip("ray", reason="Ray is an optional extra: pip install 'chi0[ray]'")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}})
    try:
        yield ray
    finally:
        ray.shutdown()


def _eval(out: Path, ckpt: Path, *extra: str) -> list[str]:
    argv = ["eval", "sim", "--policy", str(ckpt), "--out", str(out), "--trials", "5", "--seed", "300",
            "--latency", "2", "--max-steps", "25", "--perturbations", "slip_prob=0.05", *extra]
    assert main(argv) == 0
    return [r.to_json() for r in read_records(out)]


def test_eval_sim_shards_give_the_in_process_records(tmp_path: Path, tiny_checkpoint: Path,  # noqa: F811
                                                     local_ray) -> None:
    alone = _eval(tmp_path / "alone.jsonl", tiny_checkpoint)
    assert [r.seed for r in read_records(tmp_path / "alone.jsonl")] == [300, 301, 302, 303, 304]
    assert _eval(tmp_path / "pool.jsonl", tiny_checkpoint, "--workers", "2") == alone
    assert _eval(tmp_path / "ray.jsonl", tiny_checkpoint, "--workers", "2", "--backend", "ray") == alone
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # scratch shards gone
    assert (tmp_path / "ray.result.json").is_file()


def _data(root: Path):
    files = sorted((root / "data").rglob("*.parquet"))
    assert files
    return [pq.read_table(f) for f in files]


def test_sim_collect_on_ray_writes_the_local_dataset(tmp_path: Path, local_ray) -> None:
    common = ["sim", "collect", "--episodes", "3", "--seed", "11", "--max-steps", "40", "--workers", "2"]
    assert main([*common, "--out", str(tmp_path / "local")]) == 0
    assert main([*common, "--out", str(tmp_path / "ray"), "--backend", "ray"]) == 0
    local, ray = _data(tmp_path / "local"), _data(tmp_path / "ray")
    assert len(local) == len(ray)
    for a, b in zip(local, ray):
        assert a.num_rows > 0 and a.equals(b)
