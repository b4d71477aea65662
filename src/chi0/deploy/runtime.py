"""The deployment runtime: a control loop that never waits on inference, and an inference worker.

Two clocks, one logic:

- `run_simulated` — simulated time for deterministic comparisons. A request made at tick s
  is answered at tick s + d (the injected delay): the environment advances d control steps with
  the buffered (or held) actions "while the policy computes", exactly as on a robot with d ticks of
  latency, but the result depends only on seeds, never on the machine's speed.
- `AsyncRuntime` — wall-clock time for real robots: the control loop ticks at a fixed rate on
  absolute deadlines; a worker thread requests chunks back-to-back (or at its own rate), measures
  the round trip, and sets the RTC delay from the median of recent latencies.

Both apply the safety layer to every chunk and action, and on loss of the policy (any request that
raises) run out the buffer, then hold the last safe action, then resume when requests succeed.
"""

from __future__ import annotations

import math
import os
import statistics
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chi0.deploy.buffers import ActionBuffer
from chi0.deploy.safety import SafetyLayer
from chi0.utils import get_logger

__all__ = [
    "AsyncRuntime",
    "LatencyEstimator",
    "OutageTracker",
    "PolicyUnavailable",
    "RunResult",
    "SimRunConfig",
    "jitter_stats",
    "run_simulated",
    "smoothness",
]

log = get_logger(__name__)


class PolicyUnavailable(ConnectionError):
    """The policy cannot be reached (server down, connection lost); the loop holds and retries."""


_LOSS_ERRORS: tuple[type[BaseException], ...] = (ConnectionError, OSError, TimeoutError, EOFError)


class LatencyEstimator:
    """Median of the last `window` round trips; converts to a delay in control ticks."""

    def __init__(self, window: int = 10) -> None:
        self._samples: deque[float] = deque(maxlen=window)

    def add(self, seconds: float) -> None:
        self._samples.append(float(seconds))

    @property
    def median_s(self) -> float | None:
        return statistics.median(self._samples) if self._samples else None

    def delay_steps(self, period_s: float) -> int:
        """Ticks that execute while a request is in flight: ceil(median latency / period), 0 if unknown."""
        m = self.median_s
        return 0 if m is None else max(0, math.ceil(m / period_s - 1e-9))


@dataclass
class RunResult:
    """What one run executed and what happened; `summary()` is the JSON-able part."""

    actions: np.ndarray  # [T, A] executed (after safety)
    held: np.ndarray  # [T] bool: the tick held the last safe action (buffer empty)
    boundaries: list[int]  # ticks whose action is the first after a chunk was integrated
    requests: int = 0
    failures: int = 0
    chunks_integrated: int = 0
    chunks_ignored: int = 0
    safety: dict[str, int] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)
    control_period: float = 0.02
    tick_times: np.ndarray | None = None  # wall-clock mode: perf_counter at each tick
    latencies_s: list[float] = field(default_factory=list)
    outages: int = 0  # streaks of failed requests (policy unavailable)
    reconnects: int = 0  # outages that ended with a successful request

    @property
    def steps(self) -> int:
        return int(self.actions.shape[0])

    def summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "steps": self.steps,
            "requests": self.requests,
            "failures": self.failures,
            "chunks_integrated": self.chunks_integrated,
            "chunks_ignored": self.chunks_ignored,
            "held_ticks": int(self.held.sum()),
            "outages": self.outages,
            "reconnects": self.reconnects,
            "dropped_chunks": self.chunks_ignored + int(self.safety.get("chunks_rejected", 0)),
            **self.safety,
            **smoothness(self.actions, self.boundaries, self.control_period),
        }
        for key in ("is_success", "score", "retries"):
            if key in self.info:
                out[key] = self.info[key]
        if self.tick_times is not None and len(self.tick_times) > 2:
            out.update(jitter_stats(self.tick_times, self.control_period))
        if self.latencies_s:
            out["latency_median_ms"] = 1000 * statistics.median(self.latencies_s)
        return out


def smoothness(actions: np.ndarray, boundaries: list[int], period: float) -> dict[str, float]:
    """Mean absolute jerk (|Δ³a|/dt³ averaged over ticks and joints, units/s³), the mean L2 jump
    between consecutive actions at chunk boundaries and over all ticks (units/tick)."""
    a = np.asarray(actions, dtype=np.float64)
    out = {"mean_abs_jerk": float("nan"), "boundary_jump": float("nan"), "step_change": float("nan")}
    if a.shape[0] >= 4:
        out["mean_abs_jerk"] = float(np.abs(np.diff(a, n=3, axis=0)).mean() / period**3)
    if a.shape[0] >= 2:
        steps = np.linalg.norm(np.diff(a, axis=0), axis=1)  # steps[i] = |a[i+1] - a[i]|
        out["step_change"] = float(steps.mean())
        b = [i - 1 for i in boundaries if 1 <= i < a.shape[0]]
        if b:
            out["boundary_jump"] = float(steps[b].mean())
    return out


def jitter_stats(tick_times: np.ndarray, period: float) -> dict[str, float]:
    """Period jitter |Δt − period| at p50/p99/max in milliseconds, and the mean achieved rate."""
    dt = np.diff(np.asarray(tick_times, dtype=np.float64))
    jit = np.abs(dt - period) * 1000
    return {
        "jitter_p50_ms": float(np.percentile(jit, 50)),
        "jitter_p99_ms": float(np.percentile(jit, 99)),
        "jitter_max_ms": float(jit.max()),
        "rate_hz": float(1.0 / dt.mean()),
    }


def _integrate(buffer: ActionBuffer, chunk: np.ndarray, obs_step: int) -> bool:
    """Integrate a safety-checked chunk; True if the buffer took it. A chunk the buffer refuses
    (e.g. a length that differs from the first chunk's, for temporal ensembling) is counted as
    ignored, never an exception in the control loop."""
    before = buffer.integrated
    try:
        buffer.integrate(chunk, obs_step=obs_step)
    except ValueError as exc:
        buffer.ignored += 1
        log.warning("chunk refused by the %s buffer: %s", buffer.name, exc)
        return False
    return buffer.integrated > before


class OutageTracker:
    """Counts outages (streaks of failed requests) and reconnects, and spaces retries with backoff.

    The first retry waits `base`, each further consecutive failure doubles the wait up to `cap`; a
    successful request ends the outage (a reconnect) and resets the wait. Units are the caller's
    (ticks in simulated time, seconds on the wall clock).
    """

    def __init__(self, base: float, cap: float) -> None:
        self.base, self.cap = base, max(cap, base)
        self.outages = self.reconnects = self.streak = 0

    def failed(self) -> float:
        """Record a failed request; return how long to wait before the next try."""
        if self.streak == 0:
            self.outages += 1
        self.streak += 1
        return min(self.cap, self.base * 2 ** (self.streak - 1))

    def succeeded(self) -> None:
        if self.streak:
            self.reconnects += 1
            log.info("policy back after %d failed request(s)", self.streak)
        self.streak = 0


def _start_safety_at_robot(robot: Any, safety: SafetyLayer, action_dim: int | None) -> None:
    """Rate-limit the first action from where the robot is (when its state is a joint vector of the
    action's size), not from nowhere."""
    if safety.last_safe is not None or safety.config.max_delta is None:
        return
    state = robot.observe().get("observation.state")
    if state is not None and action_dim is not None and np.size(state) == action_dim:
        safety.start_from(state)


def _hold_action(robot: Any, safety: SafetyLayer, action_dim: int | None) -> np.ndarray | None:
    """With nothing ever executed, holding means commanding the robot's current joint state."""
    held = safety.filter(None)
    if held is not None:
        return held
    obs = robot.observe()
    state = obs.get("observation.state")
    if state is None:
        return None
    state = np.asarray(state, dtype=np.float32)
    if action_dim is not None and state.shape != (action_dim,):
        return None
    return safety.filter(state)


@dataclass
class SimRunConfig:
    """Simulated-time run settings. `delay` is the injected latency in control ticks."""

    delay: int = 0
    max_steps: int = 400
    request_every: int | None = None
    """Ticks between requests (the inference rate); None = back-to-back, as soon as one returns."""
    retry_after: int = 5
    """Ticks to wait after a failed request before trying again (doubling per further failure)."""
    retry_max: int = 80
    """Longest wait between retries during an outage, in ticks."""
    indicator: str | None = None
    stop_on_done: bool = True


def run_simulated(
    policy: Any,
    robot: Any,
    buffer: ActionBuffer,
    *,
    config: SimRunConfig | None = None,
    safety: SafetyLayer | None = None,
    on_tick: Callable[[int], None] | None = None,
) -> RunResult:
    """Drive `robot` with `policy` through `buffer` in simulated time (deterministic).

    At tick t: a chunk due now is checked and integrated; if none is in flight and the buffer wants
    one, the policy is asked (with the pending prefix and the estimated delay when the buffer uses
    RTC) and its answer is due at t + delay; then one action is popped, passed through the safety
    layer (or the last safe action held) and executed. `on_tick(t)` runs first each tick (tests use
    it to kill and restart a server).
    """
    cfg = config or SimRunConfig()
    if cfg.delay < 0:
        raise ValueError(f"delay: must be >= 0 ticks, got {cfg.delay}")
    safety = safety or SafetyLayer()
    action_dim = getattr(getattr(policy, "metadata", None), "action_dim", None)
    est = LatencyEstimator()
    in_flight: tuple[int, int, Any] | None = None  # (due tick, observed tick, chunk)
    next_request = 0
    actions: list[np.ndarray] = []
    held: list[bool] = []
    boundaries: list[int] = []
    requests = failures = 0
    fresh = False
    period = float(getattr(robot, "control_period", 0.02))
    outage = OutageTracker(max(1, cfg.retry_after), max(1, cfg.retry_max))
    _start_safety_at_robot(robot, safety, action_dim)

    def land(chunk: Any, obs_step: int) -> bool:
        ok = safety.check_chunk(chunk)
        if ok is None:
            log.warning("tick %d: chunk dropped by the safety layer (non-finite or wrong shape)", buffer.t)
            return False
        return _integrate(buffer, ok, obs_step)

    for t in range(cfg.max_steps):
        if on_tick is not None:
            on_tick(t)
        if in_flight is not None and in_flight[0] <= t:
            fresh |= land(in_flight[2], in_flight[1])
            in_flight = None
        if in_flight is None and t >= next_request and buffer.needs_chunk():
            obs = robot.observe()
            prefix = buffer.pending() if buffer.uses_prefix and len(buffer) else None
            delay_est = est.delay_steps(1.0) if est.median_s is not None else cfg.delay
            requests += 1
            try:
                chunk = policy.predict_chunk(obs, prefix=prefix, delay=delay_est, indicator=cfg.indicator)
            except _LOSS_ERRORS as exc:
                failures += 1
                wait = int(outage.failed())
                next_request = t + wait
                log.info("tick %d: policy unavailable (%s); holding, retrying in %d ticks", t, exc, wait)
            else:
                outage.succeeded()
                est.add(cfg.delay)  # simulated round trip, in ticks
                if cfg.request_every:
                    next_request = t + cfg.request_every
                if cfg.delay == 0:
                    fresh |= land(chunk, buffer.t)
                else:
                    in_flight = (t + cfg.delay, buffer.t, chunk)  # checked when it lands
        action = buffer.pop()
        safe = safety.filter(action)
        is_held = action is None
        if safe is None:
            safe = _hold_action(robot, safety, action_dim)
            is_held = True
        if safe is None:
            raise RuntimeError("no action to hold: the robot's observation has no usable 'observation.state'")
        if fresh and not is_held:
            boundaries.append(len(actions))
            fresh = False
        robot.act(safe)
        actions.append(safe)
        held.append(is_held)
        if cfg.stop_on_done and getattr(robot, "done", False):
            break
    return RunResult(
        actions=np.stack(actions) if actions else np.zeros((0, action_dim or 0), np.float32),
        held=np.asarray(held, dtype=bool),
        boundaries=boundaries,
        requests=requests,
        failures=failures,
        chunks_integrated=buffer.integrated,
        chunks_ignored=buffer.ignored,
        safety=safety.stats(),
        info=dict(getattr(robot, "info", {}) or {}),
        control_period=period,
        outages=outage.outages,
        reconnects=outage.reconnects,
    )


def _sleep_until(deadline: float, spin_s: float = 0.0003) -> None:
    """Sleep until `deadline` (perf_counter): an OS sleep to `spin_s` before it, then a busy spin.

    The spin does not yield: a yield (sleep(0)) hands the GIL to a busy inference thread and
    getting it back costs up to a switch interval, which is exactly the jitter this avoids.
    """
    remaining = deadline - time.perf_counter()
    if remaining > spin_s:
        time.sleep(remaining - spin_s)
    while time.perf_counter() < deadline:
        pass


class AsyncRuntime:
    """Wall-clock deployment: control loop on the calling thread, inference on a worker thread.

    The control loop pops one action per tick under a lock held only for the pop (microseconds),
    so inference never delays a tick; the worker observes, calls the policy outside the lock,
    measures the round trip and integrates the chunk with the tick its observation was taken at.
    `switch_interval_s` shortens Python's GIL switch interval during the run (restored after) so a
    CPU-bound worker cannot make the control thread wait the default 5 ms for the GIL. Ticks sleep
    to `spin_s` before the deadline and spin the rest. `realtime_priority` (Linux, needs
    CAP_SYS_NICE) runs the control thread SCHED_FIFO at that priority for the run — what a robot PC
    should do; without the permission the run continues at normal priority and logs it.
    """

    def __init__(
        self,
        policy: Any,
        robot: Any,
        buffer: ActionBuffer,
        *,
        safety: SafetyLayer | None = None,
        rate_hz: float | None = None,
        inference_rate_hz: float | None = None,
        indicator: str | None = None,
        retry_s: float = 0.2,
        retry_max_s: float = 2.0,
        latency_window: int = 10,
        switch_interval_s: float | None = 0.0002,
        spin_s: float = 0.0003,
        realtime_priority: int | None = None,
    ) -> None:
        self.policy = policy
        self.robot = robot
        self.buffer = buffer
        self.safety = safety or SafetyLayer()
        self.period = 1.0 / rate_hz if rate_hz else float(robot.control_period)
        self.inference_period = 1.0 / inference_rate_hz if inference_rate_hz else None
        self.indicator = indicator
        self.retry_s = retry_s
        self.outage = OutageTracker(retry_s, retry_max_s)
        self.latency = LatencyEstimator(latency_window)
        self.switch_interval_s = switch_interval_s
        self.spin_s = spin_s
        self.realtime_priority = realtime_priority
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._fresh = False
        self.requests = 0
        self.failures = 0
        self.latencies_s: list[float] = []
        self.worker_error: BaseException | None = None

    # -- worker ----------------------------------------------------------------------------------
    def _worker(self) -> None:
        next_slot = time.perf_counter()
        while not self._stop.is_set():
            with self._lock:
                need = self.buffer.needs_chunk()
                obs_tick = self.buffer.t
                prefix = self.buffer.pending() if (need and self.buffer.uses_prefix and len(self.buffer)) else None
            if not need:
                self._stop.wait(self.period / 2)
                continue
            obs = self.robot.observe()
            delay = self.latency.delay_steps(self.period)
            self.requests += 1
            t0 = time.perf_counter()
            try:
                chunk = self.policy.predict_chunk(obs, prefix=prefix, delay=delay, indicator=self.indicator)
            except _LOSS_ERRORS as exc:
                self.failures += 1
                wait = self.outage.failed()
                log.info("policy unavailable (%s); holding, retrying in %.2fs", exc, wait)
                self._stop.wait(wait)
                continue
            except BaseException as exc:  # a bug in the policy: stop the run, report it
                self.worker_error = exc
                self._stop.set()
                return
            rt = time.perf_counter() - t0
            self.outage.succeeded()
            self.latency.add(rt)
            self.latencies_s.append(rt)
            ok = self.safety.check_chunk(chunk)
            if ok is not None:
                with self._lock:
                    self._fresh |= _integrate(self.buffer, ok, obs_tick)
            if self.inference_period:
                next_slot += self.inference_period
                self._stop.wait(max(0.0, next_slot - time.perf_counter()))
                next_slot = max(next_slot, time.perf_counter())

    def _enter_realtime(self) -> Callable[[], None] | None:
        if self.realtime_priority is None or not hasattr(os, "sched_setscheduler"):
            return None
        try:
            old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(self.realtime_priority)))
        except (OSError, ValueError) as exc:
            log.warning("realtime priority %s not available (%s); running at normal priority",
                        self.realtime_priority, exc)
            return None
        return lambda: os.sched_setscheduler(0, old_policy, old_param)

    # -- control loop ------------------------------------------------------------------------------
    def run(self, *, max_steps: int = 500, stop_on_done: bool = True) -> RunResult:
        """Run at most `max_steps` control ticks (bounded by design), then stop the worker."""
        old_switch = sys.getswitchinterval()
        if self.switch_interval_s:
            sys.setswitchinterval(self.switch_interval_s)
        action_dim = getattr(getattr(self.policy, "metadata", None), "action_dim", None)
        worker = threading.Thread(target=self._worker, name="chi0-inference", daemon=True)
        actions: list[np.ndarray] = []
        held: list[bool] = []
        boundaries: list[int] = []
        ticks = np.zeros(max_steps, dtype=np.float64)
        n = 0
        self._stop.clear()
        _start_safety_at_robot(self.robot, self.safety, action_dim)
        restore_sched = self._enter_realtime()
        worker.start()
        try:
            deadline = time.perf_counter()
            for n in range(max_steps):
                _sleep_until(deadline, self.spin_s)
                ticks[n] = time.perf_counter()
                with self._lock:
                    action = self.buffer.pop()
                    fresh, self._fresh = self._fresh, False
                safe = self.safety.filter(action)
                is_held = action is None
                if safe is None:
                    safe = _hold_action(self.robot, self.safety, action_dim)
                    is_held = True
                if safe is not None:
                    self.robot.act(safe)
                    if fresh and not is_held:
                        boundaries.append(len(actions))
                    actions.append(safe)
                    held.append(is_held)
                deadline += self.period
                now = time.perf_counter()
                if now > deadline:  # overrun: skip missed ticks rather than bursting to catch up
                    deadline += math.ceil((now - deadline) / self.period) * self.period
                if self._stop.is_set() or (stop_on_done and getattr(self.robot, "done", False)):
                    n += 1
                    break
            else:
                n = max_steps
        finally:
            self._stop.set()
            worker.join(timeout=5.0)
            sys.setswitchinterval(old_switch)
            if restore_sched is not None:
                restore_sched()
        if self.worker_error is not None:
            raise RuntimeError(f"inference worker failed: {self.worker_error!r}") from self.worker_error
        return RunResult(
            actions=np.stack(actions) if actions else np.zeros((0, action_dim or 0), np.float32),
            held=np.asarray(held, dtype=bool),
            boundaries=boundaries,
            requests=self.requests,
            failures=self.failures,
            chunks_integrated=self.buffer.integrated,
            chunks_ignored=self.buffer.ignored,
            safety=self.safety.stats(),
            info=dict(getattr(self.robot, "info", {}) or {}),
            control_period=self.period,
            tick_times=ticks[:n],
            latencies_s=list(self.latencies_s),
            outages=self.outage.outages,
            reconnects=self.outage.reconnects,
        )
