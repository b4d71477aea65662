"""The wall-clock runtime for real robots: a control loop that never waits on inference.

The control loop ticks at a fixed rate on absolute deadlines; a worker thread requests chunks
back-to-back (or at its own rate), measures the round trip, and sets the RTC delay from the
median of recent latencies. Each tick's body (land a chunk, execute one action, record) is
`chi0.deploy.episode.TickStep`, the same step the simulated-time loop `run_simulated` runs, so
both clocks execute by the same rules.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from chi0.deploy.buffers import ActionBuffer
from chi0.deploy.episode import LOSS_ERRORS, LatencyEstimator, OutageTracker, RunResult, TickStep
from chi0.deploy.safety import SafetyLayer
from chi0.utils import get_logger

__all__ = ["AsyncRuntime"]

log = get_logger(__name__)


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
            except LOSS_ERRORS as exc:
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
            with self._lock:
                self._fresh |= self._step.land(chunk, obs_tick)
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
        self._step = step = TickStep(self.robot, self.buffer, self.safety, action_dim, require_action=False)
        worker = threading.Thread(target=self._worker, name="chi0-inference", daemon=True)
        ticks = np.zeros(max_steps, dtype=np.float64)
        n = 0
        fresh = False
        self._stop.clear()
        worker.start()  # before the switch: a thread inherits its creator's policy, and inference must not run FIFO
        restore_sched = self._enter_realtime()
        try:
            deadline = time.perf_counter()
            for n in range(max_steps):
                _sleep_until(deadline, self.spin_s)
                ticks[n] = time.perf_counter()
                with self._lock:
                    action = self.buffer.pop()
                    fresh |= self._fresh
                    self._fresh = False
                fresh = step.act(action, fresh)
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
        return step.result(requests=self.requests, failures=self.failures, control_period=self.period,
                           tick_times=ticks[:n], latencies_s=list(self.latencies_s),
                           outages=self.outage.outages, reconnects=self.outage.reconnects)
