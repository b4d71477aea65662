"""Issue 17 §3: what the soak (benchmarks/soak.py) found — malformed chunks that crashed the control
loop, a first action that skipped the rate limit, and a cache that grew with every chunk length."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.deploy import AsyncRuntime, KinematicRobot, SafetyConfig, SafetyLayer, make_buffer
from chi0.deploy.buffers import crossfade_weights
from chi0.deploy.episode import EpisodeConfig, run_simulated
from chi0.policy.protocol import PolicyMetadata


class Scripted:
    """Answers with `replies[i]` on call i (the last one repeated)."""

    def __init__(self, replies, action_dim: int = 3) -> None:
        self.replies, self.calls = replies, 0
        self.metadata = PolicyMetadata(action_dim=action_dim, chunk_length=10, control_rate_hz=50.0)

    def predict_chunk(self, observation, **kw):
        reply = self.replies[min(self.calls, len(self.replies) - 1)]
        self.calls += 1
        return reply


GOOD = np.full((10, 3), 0.1, np.float32)


@pytest.mark.parametrize("delay", [0, 3])
def test_a_ragged_chunk_is_dropped_not_a_crash(delay):
    policy = Scripted([GOOD, [[0.0, 0.0, 0.0], [0.0, 0.0]], GOOD])
    res = run_simulated(policy, KinematicRobot(np.zeros(3)), make_buffer("sync"),
                        config=EpisodeConfig(delay=delay, max_steps=40),
                        safety=SafetyLayer(SafetyConfig(max_delta=None, action_dim=3)))
    assert res.steps == 40 and res.safety["chunks_rejected"] >= 1 and np.isfinite(res.actions).all()


def test_a_chunk_the_buffer_refuses_is_ignored_in_both_loops():
    """Temporal ensembling refuses a chunk whose length differs from the first one's."""
    replies = [GOOD, np.zeros((25, 3), np.float32), GOOD]
    res = run_simulated(Scripted(replies), KinematicRobot(np.zeros(3)), make_buffer("temporal_ensembling"),
                        config=EpisodeConfig(delay=2, max_steps=40),
                        safety=SafetyLayer(SafetyConfig(max_delta=None, action_dim=3)))
    assert res.steps == 40 and res.chunks_ignored >= 1 and res.summary()["dropped_chunks"] >= 1
    rt = AsyncRuntime(Scripted(replies), KinematicRobot(np.zeros(3), control_rate_hz=200),
                      make_buffer("temporal_ensembling"), safety=SafetyLayer(SafetyConfig(max_delta=None)))
    res = rt.run(max_steps=60)  # was: RuntimeError("inference worker failed: ValueError(...)")
    assert res.steps == 60 and res.chunks_ignored >= 1


@pytest.mark.parametrize("buffer", ["sync", "naive_async", "smoothing", "temporal_ensembling"])
def test_the_first_action_is_rate_limited_from_where_the_robot_stands(buffer):
    start = np.array([0.5, -0.5, 0.0], np.float32)
    far = np.full((10, 3), -0.9, np.float32)
    res = run_simulated(Scripted([far]), KinematicRobot(start), make_buffer(buffer),
                        config=EpisodeConfig(delay=0, max_steps=20),
                        safety=SafetyLayer(SafetyConfig(lower=[-1] * 3, upper=[1] * 3, max_delta=0.1,
                                                        action_dim=3)))
    steps = np.abs(np.diff(np.concatenate([start[None], res.actions]), axis=0))
    assert steps.max() <= 0.1 + 1e-6  # was 1.4 on the very first tick


def test_crossfade_weight_cache_stays_bounded():
    for length in range(1, 2001):  # every overlap length a long run with varying chunks may see
        crossfade_weights(length)
    info = crossfade_weights.cache_info()
    assert info.currsize <= 128
    np.testing.assert_allclose(crossfade_weights(5)[:, 0], [1.0, 0.75, 0.5, 0.25, 0.0])
