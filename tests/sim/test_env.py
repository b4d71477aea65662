"""The environment: observation layout, seeding, init distributions, bad input, latency, pixels."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.sim import FAILURE_STATES, MILESTONES, NUM_STAGES, TASKS, make_env
from chi0.sim.tasks import INITS, TASK_SPECS


def test_task_tables_consistent() -> None:
    assert set(TASKS) >= {"transfer_cube", "insertion", "transfer_cube_mirrored", "insertion_mirrored"}
    for t in TASKS:
        assert sum(MILESTONES[t].values()) == 100
        assert NUM_STAGES[t] == len(TASK_SPECS[t].nominal_stage_steps)
        assert len(FAILURE_STATES[t]) >= 4


@pytest.mark.parametrize("task", ["transfer_cube", "insertion_mirrored"])
def test_observation_and_info_layout(task: str) -> None:
    env = make_env(task)
    obs, info = env.reset(seed=3)
    e_dim = 7 * len(TASK_SPECS[task].objects)
    assert obs["observation.state"].dtype == np.float32 and obs["observation.state"].shape == (14,)
    assert obs["observation.environment_state"].shape == (e_dim,)
    assert env.observation_space.contains(obs)
    assert set(info) >= {"is_success", "score", "stage", "stage_progress", "milestones", "retries"}
    # holding the current command keeps the arms where they are (state in the action layout)
    hold = env.current_action()
    for _ in range(20):
        obs, _, term, trunc, info = env.step(hold)
    np.testing.assert_allclose(obs["observation.state"][:6], hold[:6], atol=0.02)
    np.testing.assert_allclose(obs["observation.state"][7:13], hold[7:13], atol=0.02)
    assert not term and not trunc and info["score"] == 0


def test_seeded_reset_reproducible() -> None:
    env = make_env("transfer_cube", init="wide")
    a = env.reset(seed=11)[0]["observation.environment_state"]
    b = env.reset(seed=11)[0]["observation.environment_state"]
    c = env.reset(seed=12)[0]["observation.environment_state"]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def _inside(xy: np.ndarray, box: tuple[float, float, float, float]) -> bool:
    return box[0] <= xy[0] <= box[1] and box[2] <= xy[1] <= box[3]


@pytest.mark.parametrize("task", ["transfer_cube", "insertion", "transfer_cube_mirrored"])
def test_init_distributions(task: str) -> None:
    spec = TASK_SPECS[task]
    regions = spec.regions
    envs = {init: make_env(task, init=init) for init in INITS}
    for seed in range(15):
        for init, env in envs.items():
            state = env.reset(seed=seed)[0]["observation.environment_state"]
            for k, obj in enumerate(spec.objects):
                xy = state[7 * k: 7 * k + 2] * np.array([spec.x_sign, 1.0])  # back to the unmirrored frame
                if init == "ood":
                    assert not _inside(xy, regions[obj]["wide"]), (init, obj, xy)
                else:
                    assert _inside(xy, regions[obj][init]), (init, obj, xy)
                if init == "default":
                    np.testing.assert_allclose(state[7 * k + 3: 7 * k + 7], [1, 0, 0, 0], atol=1e-6)


def test_bad_input_errors() -> None:
    with pytest.raises(KeyError, match="unknown sim task"):
        make_env("stack_blocks")
    with pytest.raises(ValueError, match="init"):
        make_env("transfer_cube", init="sideways")
    with pytest.raises(ValueError, match="obs"):
        make_env("transfer_cube", obs="depth")
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['slipp_prob'\].*slip_prob"):
        make_env("transfer_cube", perturbations={"slipp_prob": 0.1})
    with pytest.raises(ValueError, match="probability"):
        make_env("transfer_cube", perturbations={"slip_prob": 2.0})
    env = make_env("transfer_cube")
    env.reset(seed=0)
    with pytest.raises(KeyError, match="unknown failure state 'peg_dropped'"):
        env.reset(seed=0, options={"failure_state": "peg_dropped"})
    with pytest.raises(KeyError, match="unknown key"):
        env.reset(options={"failure": "cube_dropped"})
    good = env.current_action()
    with pytest.raises(ValueError, match=r"shape \(13,\)"):
        env.step(good[:13])
    with pytest.raises(ValueError, match=r"shape \(2, 14\)"):
        env.step(np.stack([good, good]))
    bad = good.copy()
    bad[4] = np.nan
    with pytest.raises(ValueError, match=r"non-finite values at indices \[4\]"):
        env.step(bad)
    far = good.copy()
    far[6] = 1.7
    with pytest.raises(ValueError, match=r"action\[6\]=1.7 outside"):
        env.step(far)
    assert env.step_count == 0  # nothing was executed
    clip_env = make_env("transfer_cube", out_of_range="clip")
    clip_env.reset(seed=0)
    clip_env.step(far)  # explicit opt-in clips instead
    assert clip_env.last_action[6] == pytest.approx(1.0)


def test_state_roundtrip_is_deterministic() -> None:
    env = make_env("insertion")
    env.reset(seed=5)
    state = env.get_state()
    rng = np.random.default_rng(0)
    actions = [env.current_action() + rng.normal(0, 0.02, 14).astype(np.float32) * np.r_[np.ones(6), 0,
                                                                                         np.ones(6), 0]
               for _ in range(15)]
    first = [env.step(a)[0]["observation.state"] for a in actions]
    env.reset(options={"initial_state": state})
    second = [env.step(a)[0]["observation.state"] for a in actions]
    np.testing.assert_array_equal(np.stack(first), np.stack(second))
    with pytest.raises(ValueError, match="qpos"):
        env.reset(options={"initial_state": {**state, "qpos": state["qpos"][:5]}})


def test_pixels_observation() -> None:
    env = make_env("transfer_cube", obs="pixels", cameras=("top", "left_wrist"), image_size=(48, 64))
    obs, _ = env.reset(seed=0)
    for cam in ("top", "left_wrist"):
        img = obs[f"observation.images.{cam}"]
        assert img.dtype == np.uint8 and img.shape == (48, 64, 3)
        assert img.std() > 5  # a real rendered scene, not a blank frame
    assert not np.array_equal(obs["observation.images.top"], obs["observation.images.left_wrist"])
    with pytest.raises(ValueError, match="camera"):
        make_env("transfer_cube", obs="pixels", cameras=("ceiling",))


def test_push_and_noise_perturbations() -> None:
    still = make_env("transfer_cube")
    pushed = make_env("transfer_cube", perturbations={"push_prob": 1.0, "push_speed": 0.8})
    noisy = make_env("transfer_cube", perturbations={"action_noise": 0.05})
    out = {}
    for name, env in (("still", still), ("pushed", pushed), ("noisy", noisy)):
        env.reset(seed=1)
        hold = env.current_action()
        for _ in range(10):
            obs, *_ = env.step(hold)
        out[name] = obs
    cube_still = out["still"]["observation.environment_state"][:2]
    assert np.linalg.norm(out["pushed"]["observation.environment_state"][:2] - cube_still) > 0.01
    assert np.abs(out["noisy"]["observation.state"] - out["still"]["observation.state"]).max() > 1e-3


def test_pixels_are_honest_unless_privileged() -> None:
    """obs='pixels' gives cameras and joints only; object poses need privileged=True."""
    plain = make_env("transfer_cube", obs="pixels", image_size=(24, 32))
    obs, _ = plain.reset(seed=0)
    assert set(obs) == {"observation.state", "observation.images.top"}
    assert set(plain.observation_space.spaces) == set(obs)
    priv = make_env("transfer_cube", obs="pixels", image_size=(24, 32), privileged=True)
    obs_p, _ = priv.reset(seed=0)
    np.testing.assert_array_equal(obs_p["observation.environment_state"],
                                  make_env("transfer_cube").reset(seed=0)[0]["observation.environment_state"])
    assert "observation.environment_state" in make_env("transfer_cube").reset(seed=0)[0]  # state mode: low_dim
    plain.close()
    priv.close()
