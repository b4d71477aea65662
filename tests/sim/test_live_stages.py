"""Live stages: the env's `info["stage"]` is debounced as the post-hoc labels are, causally."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest

from chi0.sim import make_env, make_expert
from chi0.sim.operators import Operator
from chi0.sim.stages import DEFAULT_MIN_RUN, LiveStages, ground_truth_stages, runs_of


def _live(raw: list[int], drops: dict[int, str] | None = None) -> list[int]:
    f = LiveStages()
    return [f.update(r, [drops[t]] if drops and t in drops else []) for t, r in enumerate(raw)]


def test_flicker_never_shows_and_a_real_change_shows_after_min_run_steps() -> None:
    raw = [0] * 30 + [1, 1, 1, 0, 1, 1] + [1] * 20  # the reported transfer_cube pattern
    live = _live(raw)
    assert all(b >= a for a, b in itertools.pairwise(live))
    # the new run starts at frame 34 (after the blip at 33); it shows once it has lasted min_run steps
    assert live.index(1) == 34 + DEFAULT_MIN_RUN - 1
    f = LiveStages()
    for r in raw:
        f.update(r)
    assert f.start == 34 and f.steps_in_stage == len(raw) - 1 - 34  # back-dated: progress catches up
    assert _live([0] * 10 + [1] * 4 + [0] * 20) == [0] * 34  # a 4-step run is flicker


def test_a_regression_shows_only_when_a_drop_explains_it() -> None:
    raw = [0] * 20 + [1] * 20 + [0] * 15 + [1] * 20
    assert min(_live(raw)[20 + DEFAULT_MIN_RUN:]) == 1  # no drop: a detector artefact, held at 1
    f = LiveStages()
    live = [f.update(r, ["box"] if t == 47 else []) for t, r in enumerate(raw)]  # lands 7 steps after the slip
    assert live[46] == 1 and live[47] == 0  # shown when the landing is seen, back-dated to frame 40
    assert f.stage == 1 and live[55 + DEFAULT_MIN_RUN - 1] == 1
    f = LiveStages()
    for t, r in enumerate(raw[:50]):
        f.update(r, ["box"] if t == 47 else [])
    assert (f.stage, f.start, f.reason) == (0, 40, "box dropped at frame 47")
    # a drop before the higher segment began does not explain a later fall
    assert min(_live(raw, {10: "box"})[20 + DEFAULT_MIN_RUN:]) == 1


def test_a_start_of_episode_blip_gives_way_in_either_direction() -> None:
    assert _live([1, 1, 0, 0, 0, 0, 0, 0]) == [1] * 6 + [0, 0]
    assert _live([0, 0, 0, 0, 0, 0, 1, 0, 0]) == [0] * 9


def _episode(task: str, seed: int, operator: str | None) -> dict[str, Any]:
    env = make_env(task, max_steps=2 * make_env(task).max_steps if operator else None)
    _, info = env.reset(seed=seed)
    actor: Any = make_expert(env)
    if operator:
        actor = Operator(actor, operator, seed=seed)
    live, raw, drops = [info["stage"]], [info["stage_raw"]], []
    while True:
        _, _, term, trunc, info = env.step(actor.act())
        live.append(info["stage"])
        raw.append(info["stage_raw"])
        drops += [(len(raw) - 1, obj) for obj in info["drops"]]
        if term or trunc:
            return {"live": np.array(live), "raw": np.array(raw), "drops": drops}


def check_live_stages(ep: dict[str, Any]) -> bool:
    """Assert the live contract on one episode; return whether it visits the same stages as the
    post-hoc labels of its raw readings (same order, same explained regressions)."""
    live, raw, drops = ep["live"], ep["raw"], ep["drops"]
    runs = runs_of(live)
    for run in runs[1:-1]:  # the first may be cut by the start, the last by the end of the episode
        assert run.length >= DEFAULT_MIN_RUN, f"live stage flickered: {run}"
    for prev, run in itertools.pairwise(runs):
        if run.stage < prev.stage:
            since = prev.start  # the previous segment counts from its raw run's first frame (back-dated)
            while since > 0 and raw[since - 1] == prev.stage:
                since -= 1
            assert any(since <= t <= run.start for t, _ in drops), f"unexplained live regression {prev} -> {run}"
    _, segs = ground_truth_stages(ep["raw"], drops)
    return [r.stage for r in runs] == [s.stage for s in segs]


CASES = ([("transfer_cube", s, None) for s in range(24)] + [("insertion", s, None) for s in range(8)]
         + [("transfer_cube", s, "worse") for s in range(8)] + [("transfer_cube_mirrored", s, None) for s in range(4)])


def test_live_stages_over_many_seeds() -> None:
    """The detector flickers on nearly every transfer_cube seed (1-frame 1 -> 0 -> 1 blips while
    the cube changes hands); the live stage must not, over 44 episodes of four tasks/operators."""
    flickered = same = 0
    for task, seed, op in CASES:
        ep = _episode(task, seed, op)
        flickered += any(r.length < DEFAULT_MIN_RUN for r in runs_of(ep["raw"])[1:-1])
        same += check_live_stages(ep)
    assert flickered >= len(CASES) // 2  # the raw readings do flicker: the check has something to filter
    assert same >= len(CASES) - 2, f"live stages followed the post-hoc visit order on only {same}/{len(CASES)}"


@pytest.mark.slow
def test_live_stages_on_handover_bin() -> None:
    """The long task: six stages, three hand-overs; flawless and worse operators, both mirrors."""
    cases = [("handover_bin", 0, None), ("handover_bin_mirrored", 1, None), ("handover_bin", 2, "worse")]
    assert sum(check_live_stages(_episode(*c)) for c in cases) >= len(cases) - 1
