"""The evidence pipeline end to end with the real trainer, evaluator and deploy runtime (tiny sizes)."""

from __future__ import annotations

import pytest

pytest.importorskip("gym_aloha")


@pytest.mark.slow
def test_evidence_pipeline_tiny(tmp_path):
    from chi0.dagger.detect import DetectorConfig
    from chi0.dagger.evidence import EvidenceConfig, run_dagger_evidence
    from chi0.data import open_dataset
    from chi0.recipe.parts import default_evidence_parts
    from chi0.sim.collect import CollectConfig as DemoConfig
    from chi0.sim.collect import collect as collect_demos

    demos = tmp_path / "demos"
    collect_demos(demos, DemoConfig(task="transfer_cube", episodes=3, obs="state", video_codec="h264"))
    parts = default_evidence_parts(train_steps=5, trials=1)
    cfg = EvidenceConfig(arms=("demos", "heuristic", "standard", "mirror"), heuristic_episodes=1,
                         max_standard_episodes=4, slip_prob=0.0,  # no slips: the expert's corrections succeed
                         detector=DetectorConfig(patience=40))
    result = run_dagger_evidence(demos, tmp_path / "work", config=cfg, **parts)
    n_demo = open_dataset(demos).num_frames
    arms = result["arms"]
    assert arms["heuristic"]["frames"] == n_demo + result["heuristic_added_frames"]
    assert arms["standard"]["frames"] == n_demo + result["standard_added_frames"]
    assert arms["mirror"]["frames"] == 2 * n_demo
    for arm in cfg.arms:
        assert 0.0 <= arms[arm]["transfer_cube"]["success_rate"]["mean"] <= 100.0
    assert "transfer_cube_mirrored" in arms["mirror"] and "transfer_cube_mirrored" in arms["demos"]
    merged = open_dataset(arms["standard"]["dataset"])
    assert {0, 1} >= set(merged.columns()["intervention"].tolist())
    assert (tmp_path / "work" / "dagger_evidence.json").is_file()
    report = (tmp_path / "work" / "dagger_evidence.md").read_text()
    assert "## Evaluated on `transfer_cube`" in report and "## Evaluated on `transfer_cube_mirrored`" in report
    for arm in cfg.arms:  # one row per arm, with its training frame count
        assert f"| {arm} | {arms[arm]['frames']} |" in report
    assert (tmp_path / "work" / "dagger_evidence.png").read_bytes()[:4] == b"\x89PNG"
