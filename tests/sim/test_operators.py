"""Operator profiles: parsing, assignment, recorded metadata, and the quality order."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from chi0.sim.collect import CollectConfig, collect, run_episode
from chi0.sim.operators import OPERATORS, assign_operators, parse_mixture

data = pytest.importorskip("chi0.data")


def test_parse_and_assign() -> None:
    mix = parse_mixture("better:0.3,okay:0.4,worse:0.3")
    assert mix == pytest.approx({"better": 0.3, "okay": 0.4, "worse": 0.3})
    names = assign_operators(mix, 10)
    assert [names.count(n) for n in OPERATORS] == [3, 4, 3]
    assert parse_mixture("worse") == {"worse": 1.0}
    with pytest.raises(KeyError, match="unknown profile 'expert'"):
        parse_mixture("expert:1")
    with pytest.raises(ValueError, match="not a number"):
        parse_mixture("okay:x")


def _rows(task: str, n: int, profiles: tuple[str, ...] = OPERATORS) -> dict[str, dict[str, float]]:
    rows = {}
    for name in profiles:
        infos = [run_episode(CollectConfig(task=task, episodes=n, operators={name: 1}), i)["info"] for i in range(n)]
        rows[name] = {"sr": np.mean([r["success"] for r in infos]), "sec": np.mean([r["seconds"] for r in infos]),
                      "trouble": np.mean([r["retries"] + r["operator_drops"] for r in infos])}
    return rows


def _ordered(task: str, n: int, okay_trouble_between: bool = True) -> None:
    rows = _rows(task, n)
    assert rows["better"]["sec"] < rows["okay"]["sec"] < rows["worse"]["sec"]
    assert rows["better"]["trouble"] <= rows["okay"]["trouble"] <= rows["worse"]["trouble"] or (
        not okay_trouble_between and rows["better"]["trouble"] < min(rows["okay"]["trouble"], rows["worse"]["trouble"]))
    assert rows["better"]["sr"] >= rows["worse"]["sr"] and rows["better"]["sr"] >= 0.75


def test_profiles_are_ordered_on_seeded_episodes() -> None:
    """better faster and steadier than okay, okay than worse (8 seeds each, same initial states)."""
    _ordered("transfer_cube", 8)


@pytest.mark.slow
def test_profiles_are_ordered_on_the_long_horizon_task() -> None:
    _ordered("handover_bin", 4)


def test_collect_records_operator_per_episode_and_frame(tmp_path: Path) -> None:
    out = tmp_path / "ops"
    res = collect(out, CollectConfig(task="transfer_cube", episodes=3, operators="better:1,worse:2",
                                     keep_failures=True, extra_steps_after_success=0))
    ds = data.open_dataset(out)
    assert ds.num_episodes == 3 and "operator_index" in ds.features
    names = [ds.episode_info(e)["operator"] for e in range(3)]
    assert sorted(names) == ["better", "worse", "worse"]
    for e, name in enumerate(names):
        col = ds.episode(e)["operator_index"].reshape(-1)
        assert np.all(col == OPERATORS.index(name))
        assert 0.4 <= ds.episode_info(e)["operator_speed"] <= 1.2
    assert set(res["operators"]) == {"better", "worse"} and res["operators"]["worse"]["episodes"] == 2


def test_failed_operator_episodes_are_dropped_unless_kept(tmp_path: Path) -> None:
    cfg = CollectConfig(task="transfer_cube", episodes=2, operators="worse:1", max_steps=40)
    with pytest.raises(ValueError, match="keep-failures"):
        collect(tmp_path / "none", cfg)
    res = collect(tmp_path / "kept", CollectConfig(**{**cfg.__dict__, "keep_failures": True}))
    assert res["episodes_written"] == 2 and res["success_rate"] == 0.0


def test_cli_operators(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from chi0.cli.main import main

    out = tmp_path / "cli_ops"
    assert main(["sim", "collect", "--task", "transfer_cube", "--episodes", "1", "--workers", "1",
                 "--operators", "better:1", "--keep-failures", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "operator better:" in printed and "sim collect:" in printed
    assert data.open_dataset(out).episode_info(0)["operator"] == "better"
    assert main(["sim", "collect", "--operators", "expert:1", "--out", str(tmp_path / "bad")]) == 1
    assert "unknown profile 'expert'" in capsys.readouterr().err


@pytest.mark.slow
def test_better_and_worse_operators_are_apart_on_the_towel() -> None:
    """Cloth episodes are long (20-70 simulated seconds), so `make test` checks the two ends on one seed;
    the three-way order is `-m evidence` below and the 100-episode table in docs/sim.md."""
    rows = _rows("towel_fold", 1, ("better", "worse"))
    better, worse = rows["better"], rows["worse"]
    assert better["sr"] == 1.0
    assert better["sec"] < worse["sec"] and better["trouble"] < worse["trouble"]


@pytest.mark.evidence
def test_profiles_are_ordered_on_the_towel() -> None:
    """On cloth, okay's and worse's retries overlap at a few seeds (a regrasp can take one try or five);
    better must still be the steadiest. The three-way order over >= 100 episodes is in docs/sim.md."""
    _ordered("towel_fold", 3, okay_trouble_between=False)
