"""On a dataset written by the real LeRobot library (video cameras): annotate, train with images, label."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from chi0.advantage import AdvantageTrainConfig, annotate_dataset, label_dataset, load_table, train_estimator
from chi0.data import open_dataset


def _annotated(lerobot_fixtures: Path, tmp_path: Path) -> tuple[Path, Path, Any]:
    """The LeRobot video fixture annotated with two stages per episode (split at the middle)."""
    src = lerobot_fixtures / "v30_aloha_video"
    ds = open_dataset(src)
    bounds = {str(e): [n // 2] for e, n in enumerate(ds.episode_lengths)}
    f = tmp_path / "b.json"
    f.write_text(json.dumps({"num_stages": 2, "episodes": bounds}))
    ann = tmp_path / "ann"
    annotate_dataset(src, f, ann)
    return src, ann, ds


def test_video_dataset_annotate_train_with_camera_and_label(lerobot_fixtures: Path, tmp_path: Path) -> None:
    _, ann, ds = _annotated(lerobot_fixtures, tmp_path)
    cam = "observation.images.top"
    table = load_table(ann, camera_keys=[cam], image_size=(32, 32))
    assert table.images[0][cam].shape == (ds.episode_lengths[0], 32, 32, 3)
    assert table.images[0][cam].dtype == np.uint8 and table.images[0][cam].std() > 0
    train_estimator(ann, tmp_path / "est", AdvantageTrainConfig(
        variant="stage", steps=3, batch_size=8, hidden_dim=16, camera_keys=(cam,), image_size=(32, 32),
        use_shared_trainer=False))
    out = tmp_path / "lab"
    res = label_dataset(ann, tmp_path / "est", out, interval=10, top=0.3, per_stage=True)
    lab = open_dataset(out)
    assert lab.camera_keys == ds.camera_keys and lab.num_frames == ds.num_frames
    ind = np.concatenate([lab.episode(e)["advantage_indicator"] for e in range(lab.num_episodes)])
    stage = np.concatenate([lab.episode(e)["stage_index"] for e in range(lab.num_episodes)])
    assert res["frames"] == ds.num_frames
    for k in (0, 1):
        assert ind[stage == k].sum() == round(0.3 * (stage == k).sum())
    assert lab.image(cam, 5).shape == (48, 64, 3)


def test_pretrained_backbone_encodes_images_stays_frozen_and_travels_in_the_checkpoint(lerobot_fixtures: Path,
                                                                                        tmp_path: Path) -> None:
    import torch

    from chi0.advantage import load_estimator
    from chi0.policy.backbone import ResNetBackbone, save_backbone

    _, ann, _ = _annotated(lerobot_fixtures, tmp_path)
    torch.manual_seed(3)
    bcfg = {"architecture": "chi0_resnet", "widths": [8, 16], "blocks": [1, 1]}
    backbone = ResNetBackbone(bcfg["widths"], bcfg["blocks"])
    bdir = save_backbone(tmp_path / "backbone", backbone, bcfg)
    cam = "observation.images.top"
    model, _ = train_estimator(ann, tmp_path / "est", AdvantageTrainConfig(
        variant="stage", steps=3, batch_size=8, hidden_dim=16, camera_keys=(cam,), image_size=(32, 32),
        image_encoder="backbone", backbone_path=str(bdir), use_shared_trainer=False))
    trained_bb = next(m for m in model.modules() if isinstance(m, ResNetBackbone))
    for k, v in backbone.state_dict().items():  # frozen: weights and BN statistics untouched by training
        assert torch.equal(v, trained_bb.state_dict()[k]), k
    reloaded = load_estimator(tmp_path / "est")
    assert reloaded.config.backbone_config == bcfg
    for k, v in model.state_dict().items():
        assert torch.equal(v, reloaded.state_dict()[k]), k
