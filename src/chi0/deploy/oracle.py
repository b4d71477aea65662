"""An oracle chunk policy for the simulated benchmark: the scripted expert rolled out H steps ahead.

It answers each request with the actions the closed-loop expert would take over the next H ticks,
computed in a private copy of the simulation cloned from the robot's true state at request time
(privileged: it reads the env, not the observation). Optional per-chunk noise — an offset plus a
drift across the chunk, fresh for every chunk — models the chunk-to-chunk inconsistency of a
learned policy, which is what makes chunk boundaries jump. Given an RTC prefix it returns the
idealised inpainting result (the chunk blended into the prefix with RTC's soft mask), since the
scripted expert has no flow to guide. It lets buffer strategies be compared
on the task before any policy is trained; it is not a learned policy and results say so.

The expert has memory (speed-limited reference poses, gripper ramps, "closing for n steps"
counters). A fresh expert per request would forget it and stall when requests come often, so the
oracle keeps the memory after each planned step and resumes the next plan from the memory after
the number of ticks that actually elapsed since the previous request.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from chi0.policy.protocol import Indicator, Observation, PolicyMetadata

__all__ = ["ExpertChunkPolicy"]

_ENV_FIELDS = {"env", "spec", "ctl", "arm", "ik", "side"}


def _memory(expert: Any) -> dict[str, Any]:
    own = {k: copy.deepcopy(v) for k, v in vars(expert).items() if k not in _ENV_FIELDS}
    arms = {side: {k: copy.deepcopy(v) for k, v in vars(c).items() if k not in _ENV_FIELDS}
            for side, c in expert.ctl.items()}
    return {"own": own, "arms": arms}


def _restore(expert: Any, mem: dict[str, Any]) -> None:
    for k, v in mem["own"].items():
        setattr(expert, k, copy.deepcopy(v))
    for side, fields in mem["arms"].items():
        for k, v in fields.items():
            setattr(expert.ctl[side], k, copy.deepcopy(v))



class ExpertChunkPolicy:
    """`Policy` whose chunk is the expert's next `chunk_length` actions from the robot's current state."""

    def __init__(self, robot: Any, *, chunk_length: int = 50, chunk_noise: float = 0.0, seed: int = 0,
                 rtc_schedule: str | None = "exp") -> None:
        from chi0.sim import make_env

        env = getattr(robot, "env", None)
        if env is None or not hasattr(env, "get_state"):
            raise TypeError("ExpertChunkPolicy: needs a SimRobot over chi0.sim.make_env (it reads env.get_state())")
        self.env = env
        self.plan_env = make_env(env.task, seed=seed, max_steps=10**6)
        self.plan_env.reset(seed=seed)
        self.chunk_length = int(chunk_length)
        self.chunk_noise = float(chunk_noise)
        self.rtc_schedule = rtc_schedule
        self._rng = np.random.default_rng(seed)
        self.calls = 0
        self._memories: list[dict[str, Any]] = []
        self._last_tick: int | None = None
        lo, hi = env.action_space.low, env.action_space.high
        self._lo, self._hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
        self._metadata = PolicyMetadata(
            action_dim=int(lo.shape[0]), chunk_length=self.chunk_length, control_rate_hz=50.0,
            state_dim=int(lo.shape[0]),
            extra={"policy_type": "expert_oracle", "chunk_noise": self.chunk_noise, "task": env.task},
        )

    @property
    def metadata(self) -> PolicyMetadata:
        return self._metadata

    def predict_chunk(self, observation: Observation, *, prefix: np.ndarray | None = None, delay: int = 0,
                      indicator: Indicator = None) -> np.ndarray:
        from chi0.sim import make_expert

        self.calls += 1
        plan = self.plan_env
        plan.set_state(self.env.get_state())
        plan.facts = plan.reader.read(plan.data)  # what the expert reads; set_state leaves it stale
        expert = make_expert(plan)
        tick = int(getattr(self.env, "step_count", 0))
        if self._last_tick is not None and self._memories:
            elapsed = tick - self._last_tick
            if elapsed >= 1:  # beyond the plan (e.g. sync waited): the robot ran it all, then held
                _restore(expert, self._memories[min(elapsed, len(self._memories)) - 1])
        self._last_tick = tick
        self._memories = []
        out = np.empty((self.chunk_length, self._metadata.action_dim), np.float32)
        for i in range(self.chunk_length):
            a = np.clip(expert.act(), self._lo, self._hi)
            out[i] = a
            self._memories.append(_memory(expert))
            plan.step(a)
        if self.chunk_noise:
            A = out.shape[1]
            offset = self._rng.standard_normal(A) * self.chunk_noise
            drift = self._rng.standard_normal(A) * self.chunk_noise
            ramp = np.linspace(0.0, 1.0, self.chunk_length, dtype=np.float32)[:, None]
            out = np.clip(out + (offset + ramp * drift).astype(np.float32), self._lo, self._hi)
        if prefix is not None and len(prefix) and self.rtc_schedule is not None:
            out = self._inpaint(out, np.asarray(prefix, np.float32), int(delay))
        return out

    def _inpaint(self, chunk: np.ndarray, prefix: np.ndarray, delay: int) -> np.ndarray:
        """Idealised RTC: blend the chunk into the frozen prefix with RTC's soft mask W (1 for the first
        `delay` actions, decaying after) — the fixed point guided inpainting aims at."""
        from chi0.policy.rtc import prefix_weights

        P = min(len(prefix), len(chunk))
        w = prefix_weights(len(chunk), P, delay, self.rtc_schedule).numpy()[:P, None]
        chunk = chunk.copy()
        chunk[:P] = w * prefix[:P] + (1.0 - w) * chunk[:P]
        return chunk

    def close(self) -> None:
        self.plan_env.close()
