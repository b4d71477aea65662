"""Shared helpers for the sim tests: run the expert for an episode."""

from __future__ import annotations

from typing import Any

import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gym_aloha")


def _run_expert(env: Any, *, seed: int, options: dict[str, Any] | None = None) -> dict[str, Any]:
    """One expert episode; returns final info plus per-step expert stages and infos."""
    from chi0.sim import make_expert

    env.reset(seed=seed, options=options)
    expert = make_expert(env)
    stages, infos = [], []
    while True:
        action = expert.act()
        stages.append(expert.stage)
        _, _, term, trunc, info = env.step(action)
        infos.append(info)
        if term or trunc:
            break
    return {"info": info, "stages": stages, "infos": infos}


@pytest.fixture
def run_expert():
    return _run_expert
