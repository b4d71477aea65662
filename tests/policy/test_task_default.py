"""`predict_chunk` without a `task`: a one-task checkpoint uses its task, a several-task one refuses, and an
unseen task is warned about — never a silent fall-back to a prompt the policy was not trained on."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from chi0.policy import FlowMatchingPolicy, load_policy, save_checkpoint

from .policy_helpers import small_config


def _checkpoint(tmp_path, tasks):
    torch.manual_seed(0)
    cfg = small_config(env_state_dim=0, tasks=list(tasks))
    path = tmp_path / "ckpt"
    save_checkpoint(FlowMatchingPolicy(cfg), path)
    return path


def _obs(**kw):
    return {"observation.state": np.zeros(14, np.float32), **kw}


def test_one_task_checkpoint_defaults_to_its_task(tmp_path, caplog):
    path = _checkpoint(tmp_path, ["transfer the cube"])
    policy = load_policy(path, seed=0)
    with caplog.at_level("INFO"):
        missing = policy.predict_chunk(_obs())
    assert "using the checkpoint's training task 'transfer the cube'" in caplog.text
    given = load_policy(path, seed=0).predict_chunk(_obs(task="transfer the cube"))
    empty = load_policy(path, seed=0).predict_chunk(_obs(task=""))
    np.testing.assert_array_equal(missing, given)  # the same prompt, so the same chunk
    np.testing.assert_array_equal(empty, given)


def test_several_tasks_need_a_task_and_unseen_tasks_are_warned(tmp_path, caplog):
    policy = load_policy(_checkpoint(tmp_path, ["pick", "place"]), seed=0)
    with pytest.raises(KeyError, match="missing 'task'.*trained on 2 tasks"):
        policy.predict_chunk(_obs())
    policy.predict_chunk(_obs(task="place, Advantage: positive"))  # a trained task with the indicator suffix
    assert "not one checkpoint" not in caplog.text
    with caplog.at_level("WARNING"):
        policy.predict_chunk(_obs(task="wipe"))
    assert "task 'wipe' is not one checkpoint" in caplog.text
