"""One deployment episode: its config, the per-tick step both clocks share, the simulated loop and
the same loop N-wide (`run_lockstep`: many episodes, one batched policy call per tick).

Every job that runs a policy on a robot — `chi0 deploy`, the buffer × delay comparison, the
simulated evaluation trials, DAgger's policy runner — runs the same episode: a buffer built by
name, a safety layer sized from the robot's action bounds, then ticks. Writing that once is what
keeps evaluation, evidence and deployment executing identical actions for identical seeds.

Two clocks drive the same `TickStep`:

- `run_simulated` (here) — simulated time for deterministic comparisons. A request made at tick
  s is answered at tick s + d (the injected delay): the environment advances d control steps with
  the buffered (or held) actions "while the policy computes", exactly as on a robot with d ticks
  of latency, but the result depends only on seeds, never on the machine's speed.
- `chi0.deploy.runtime.AsyncRuntime` — wall-clock time for real robots (a control thread and an
  inference worker).

Both apply the safety layer to every chunk and action, and on loss of the policy (any request
that raises a connection error) run out the buffer, then hold the last safe action, then resume
when requests succeed.

Early ends (simulated time, `EpisodeConfig.early_end`): a trial that can no longer succeed stops
with a recorded reason instead of running to its limit — the robot says so (`info["hopeless"]`,
a sim task family's check: an object off the table, the towel on the floor), or its progress
(`info` score, milestones, live stage) has not risen for `no_progress_steps` ticks.
`ProgressWatch` applies both rules to every simulated episode, early ends on or off, so a run
with them off still records when they would have fired (`RunResult.would_end`, the longest stall).
"""

from __future__ import annotations

import math
import statistics
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chi0.deploy.buffers import ActionBuffer, make_buffer
from chi0.deploy.safety import SafetyConfig, SafetyLayer
from chi0.keys import STATE_KEY
from chi0.utils import get_logger

__all__ = [
    "END_REASONS",
    "LOSS_ERRORS",
    "ChunkRequest",
    "EpisodeConfig",
    "LatencyEstimator",
    "OutageTracker",
    "PolicyUnavailable",
    "ProgressWatch",
    "RunResult",
    "SimulatedEpisode",
    "TickStep",
    "answer_requests",
    "env_kwargs_for",
    "jitter_stats",
    "noise_streams",
    "robot_safety",
    "run_episode",
    "run_lockstep",
    "run_simulated",
    "smoothness",
    "start_episode",
]

log = get_logger(__name__)


class PolicyUnavailable(ConnectionError):
    """The policy cannot be reached (server down, connection lost); the loop holds and retries."""


LOSS_ERRORS: tuple[type[BaseException], ...] = (ConnectionError, OSError, TimeoutError, EOFError)
"""Exceptions of `predict_chunk` that mean "the policy is unreachable": hold and retry, don't crash."""


@dataclass(frozen=True)
class EpisodeConfig:
    """How one episode runs: the buffer strategy, the safety limit, the clock's settings.

    `delay` is the injected latency in control ticks (simulated time). Job configs
    (`DeployConfig`, `chi0.eval.sim.SimTrialConfig`, the recipe) describe *which* episodes to run;
    this describes how each one runs, so they all build one of these.
    """

    buffer: str = "smoothing"
    buffer_params: dict[str, Any] = field(default_factory=dict)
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
    max_delta: float | None = 0.2
    """Safety layer: largest joint change per control tick; None disables the limit."""
    early_end: bool = False
    """End the episode (simulated time) once it can no longer succeed: the robot's `info["hopeless"]`
    names why, or no progress for `no_progress_steps` ticks (`ProgressWatch`). Off: the rules are
    still watched and what they would have done recorded (`RunResult.would_end`)."""
    no_progress_steps: int | None = None
    """Ticks without progress (score, milestones or live stage rising in the robot's `info`) that end
    an episode with early ends on; None: no such rule (only `hopeless` ends early)."""

    def __post_init__(self) -> None:  # an EpisodeConfig that exists is a valid one (chi0.utils.config)
        if self.delay < 0:
            raise ValueError(f"delay: must be >= 0 ticks, got {self.delay}")
        if self.no_progress_steps is not None and self.no_progress_steps < 1:
            raise ValueError(f"no_progress_steps: must be >= 1 tick (or None: no such rule), got "
                             f"{self.no_progress_steps}")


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
    end_reason: str | None = None  # why it ended (END_REASONS); None: a loop that does not say (wall clock)
    would_end: tuple[str, int] | None = None  # the first early end the rules called for, (reason, tick)
    longest_stall: int | None = None  # most ticks in a row without progress; None: the robot reports none
    progress_steps: list[int] = field(default_factory=list)  # ticks after which progress rose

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
        if self.end_reason is not None:
            out["end_reason"] = self.end_reason
        if self.longest_stall is not None:
            out["longest_stall_ticks"] = self.longest_stall
        return out


END_REASONS = ("success", "time_limit", "stopped", "no_progress")
"""How a simulated episode ends: the robot reports success; the step limit (the episode's or the
env's own); the robot stopped by itself (`done` without success or limit: a driver fault); no
progress for `no_progress_steps` ticks; or, beyond these, the reason the robot's `info["hopeless"]`
gives (a sim task family's: "object_off_table", "towel_on_floor")."""


class ProgressWatch:
    """The early-end rules of one episode, fed the robot's `info` after every tick.

    Progress is any rise of the task score, of the number of milestones reached, or of the live
    (debounced) stage — the facts every simulated trial records; a stage regained after a drop
    counts too, so a policy that retries is never called stalled. The stall is the number of
    ticks since the last progress (or the start). A robot whose `info` carries none of these keys
    (a real arm) has no stall; `info["hopeless"]` (a reason string) is read either way.
    """

    KEYS = ("score", "milestones", "stage")

    def __init__(self, info: Any, no_progress_steps: int | None) -> None:
        info = info or {}
        self.no_progress_steps = no_progress_steps
        self.tracks = any(k in info for k in self.KEYS)
        self._level = self._read(info)
        self.last_progress = 0
        self.longest_stall = 0
        self.progress_steps: list[int] = []
        self.would_end: tuple[str, int] | None = None

    @staticmethod
    def _read(info: Any) -> tuple[float, int, int]:
        return (float(info.get("score") or 0), len(info.get("milestones") or ()), int(info.get("stage") or 0))

    def update(self, info: Any, t: int) -> str | None:
        """Read `info` after tick `t` (ticks executed so far); the reason to end now, or None. The
        first reason is kept in `would_end`."""
        info = info or {}
        reason = info.get("hopeless") or None
        if self.tracks:
            level = self._read(info)
            if any(now > before for now, before in zip(level, self._level)):
                self.last_progress = t
                self.progress_steps.append(t)
            self._level = level
            stall = t - self.last_progress
            self.longest_stall = max(self.longest_stall, stall)
            if reason is None and self.no_progress_steps is not None and stall >= self.no_progress_steps:
                reason = "no_progress"
        if reason is not None and self.would_end is None:
            self.would_end = (str(reason), t)
        return reason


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


def robot_safety(robot: Any, action_dim: int | None, max_delta: float | None) -> SafetyLayer:
    """Safety limits from the robot's action bounds (when it has them) and a max change per tick."""
    limits = getattr(robot, "action_limits", None)
    lo, hi = (None, None) if limits is None else (limits[0].tolist(), limits[1].tolist())
    return SafetyLayer(SafetyConfig(lower=lo, upper=hi, max_delta=max_delta, action_dim=action_dim))


def env_kwargs_for(policy: Any) -> dict[str, Any]:
    """Ask the simulator for what the policy consumes: pixels for its cameras at its image size."""
    meta = policy.metadata
    if not meta.cameras:
        return {"obs": "state"}
    kw: dict[str, Any] = {"obs": "pixels", "cameras": tuple(meta.cameras)}
    if int((meta.extra or {}).get("env_state_dim") or 0) > 0:
        kw["privileged"] = True  # trained on privileged pixels+poses data: it needs the poses too
    shape = (meta.extra or {}).get("image_shape")
    if shape and len(shape) == 3:
        kw["image_size"] = (int(shape[1]), int(shape[2]))
    return kw


def policy_action_dim(policy: Any) -> int | None:
    """The policy's action dimension when its metadata states one (0 and missing mean "unknown")."""
    return getattr(getattr(policy, "metadata", None), "action_dim", None) or None


class TickStep:
    """The per-tick body both clocks share: land a chunk, execute one action, record the run.

    `land` checks a chunk with the safety layer and integrates it into the buffer (True when the
    buffer took it as a new chunk); `act` filters the popped action (or holds the last safe one,
    or — before anything was executed — the robot's current joint state), commands the robot and
    records it, marking the first executed action after a new chunk as a chunk boundary. The
    caller owns the clock and any locking around the buffer.
    """

    def __init__(self, robot: Any, buffer: ActionBuffer, safety: SafetyLayer, action_dim: int | None, *,
                 require_action: bool = True) -> None:
        self.robot = robot
        self.buffer = buffer
        self.safety = safety
        self.action_dim = action_dim
        self.require_action = require_action
        """True: a tick with nothing to execute or hold is an error (simulated time); False: skip it."""
        self.actions: list[np.ndarray] = []
        self.held: list[bool] = []
        self.boundaries: list[int] = []
        self._start_safety_at_robot()

    def _start_safety_at_robot(self) -> None:
        """Rate-limit the first action from where the robot stands (when its state is a joint vector
        of the action's size), not from nowhere: a first chunk far away must not be one jump."""
        if self.safety.last_safe is not None or self.safety.config.max_delta is None or self.action_dim is None:
            return
        state = self.robot.observe().get(STATE_KEY)
        if state is not None and np.size(state) == self.action_dim:
            self.safety.start_from(state)

    def land(self, chunk: Any, obs_step: int) -> bool:
        """Check `chunk` and integrate it; a chunk the safety layer drops or the buffer refuses (e.g.
        another length for temporal ensembling) is counted, never an exception in the loop."""
        ok = self.safety.check_chunk(chunk)
        if ok is None:
            log.warning("tick %d: chunk dropped by the safety layer (non-finite or wrong shape)", self.buffer.t)
            return False
        before = self.buffer.integrated
        try:
            self.buffer.integrate(ok, obs_step=obs_step)
        except ValueError as exc:
            self.buffer.ignored += 1
            log.warning("tick %d: chunk refused by the %s buffer: %s", self.buffer.t, self.buffer.name, exc)
            return False
        return self.buffer.integrated > before

    def _hold_action(self) -> np.ndarray | None:
        """With nothing ever executed, holding means commanding the robot's current joint state."""
        held = self.safety.filter(None)
        if held is not None:
            return held
        state = self.robot.observe().get(STATE_KEY)
        if state is None:
            return None
        state = np.asarray(state, dtype=np.float32)
        if self.action_dim is not None and state.shape != (self.action_dim,):
            return None
        return self.safety.filter(state)

    def act(self, action: np.ndarray | None, fresh: bool) -> bool:
        """Execute `action` (popped from the buffer; None = empty). Returns whether `fresh` (a new
        chunk landed) is still to be marked, i.e. this tick only held."""
        safe = self.safety.filter(action)
        is_held = action is None
        if safe is None:
            safe = self._hold_action()
            is_held = True
        if safe is None:
            if self.require_action:
                raise RuntimeError("no action to hold: the robot's observation has no usable 'observation.state'")
            return fresh
        self.robot.act(safe)
        if fresh and not is_held:
            self.boundaries.append(len(self.actions))
            fresh = False
        self.actions.append(safe)
        self.held.append(is_held)
        return fresh

    def result(self, *, requests: int, failures: int, control_period: float, **extra: Any) -> RunResult:
        return RunResult(
            actions=np.stack(self.actions) if self.actions else np.zeros((0, self.action_dim or 0), np.float32),
            held=np.asarray(self.held, dtype=bool),
            boundaries=self.boundaries,
            requests=requests,
            failures=failures,
            chunks_integrated=self.buffer.integrated,
            chunks_ignored=self.buffer.ignored,
            safety=self.safety.stats(),
            info=dict(getattr(self.robot, "info", {}) or {}),
            control_period=control_period,
            **extra,
        )


@dataclass
class ChunkRequest:
    """What one episode asks the policy for at one tick (the arguments of `predict_chunk`)."""

    observation: dict[str, Any]
    prefix: np.ndarray | None
    delay: int
    indicator: str | None


class SimulatedEpisode:
    """One simulated-time episode as a state machine split at the policy call.

    A tick is `begin_tick()` (land the chunk due now; return a `ChunkRequest` when the buffer wants
    one and none is in flight), then `answer(chunk)` or `fail(exc)` for that request, then
    `end_tick()` (execute one action through `TickStep`). `run_simulated` drives one of these with
    `predict_chunk`; `run_lockstep` drives many in lockstep and answers all their requests of a
    tick with one batched policy call — the same code per episode, so both give the same actions.
    """

    def __init__(self, robot: Any, buffer: ActionBuffer, *, config: EpisodeConfig | None = None,
                 safety: SafetyLayer | None = None, action_dim: int | None = None) -> None:
        self.config = cfg = config or EpisodeConfig()  # validated when built
        self.robot = robot
        self.buffer = buffer
        self.step = TickStep(robot, buffer, safety or SafetyLayer(), action_dim)
        self.t = 0
        self.finished = cfg.max_steps <= 0
        self.requests = self.failures = 0
        self._est = LatencyEstimator()
        self._outage = OutageTracker(max(1, cfg.retry_after), max(1, cfg.retry_max))
        self._in_flight: tuple[int, int, Any] | None = None  # (due tick, observed tick, chunk)
        self._next_request = 0
        self._fresh = False
        self._asking = False
        self._asked_at = 0
        self.end_reason: str | None = "time_limit" if self.finished else None
        self.watch = ProgressWatch(getattr(robot, "info", None), cfg.no_progress_steps)

    def begin_tick(self) -> ChunkRequest | None:
        """Land the chunk due at this tick; the request to make now, if any."""
        cfg, buffer, t = self.config, self.buffer, self.t
        if self._in_flight is not None and self._in_flight[0] <= t:
            self._fresh |= self.step.land(self._in_flight[2], self._in_flight[1])
            self._in_flight = None
        if self._in_flight is None and t >= self._next_request and buffer.needs_chunk():
            prefix = buffer.pending() if buffer.uses_prefix and len(buffer) else None
            delay_est = self._est.delay_steps(1.0) if self._est.median_s is not None else cfg.delay
            self.requests += 1
            self._asking = True
            self._asked_at = buffer.t  # the observation's step, whether `execute` runs before the answer or not
            return ChunkRequest(self.robot.observe(), prefix, delay_est, cfg.indicator)
        return None

    def answer(self, chunk: Any) -> None:
        """The policy answered this tick's request: due now (delay 0) or `delay` ticks later."""
        cfg, t = self.config, self.t
        self._asking = False
        self._outage.succeeded()
        self._est.add(cfg.delay)  # simulated round trip, in ticks
        if cfg.request_every:
            self._next_request = t + cfg.request_every
        if cfg.delay == 0:
            self._fresh |= self.step.land(chunk, self._asked_at)
        else:
            self._in_flight = (t + cfg.delay, self._asked_at, chunk)  # checked when it lands

    def fail(self, exc: BaseException) -> None:
        """The policy was unreachable for this tick's request: hold, retry with backoff (`OutageTracker`)."""
        self._asking = False
        self.failures += 1
        wait = int(self._outage.failed())
        self._next_request = self.t + wait
        log.info("tick %d: policy unavailable (%s); holding, retrying in %d ticks", self.t, exc, wait)

    def end_tick(self) -> bool:
        """Execute this tick's action; True once the episode is over (done or out of steps)."""
        self.execute()
        return self.advance()

    @property
    def acts_before_answer(self) -> bool:
        """With an injected delay the answer of this tick lands `delay` ticks later, so this tick's
        action is already fixed at `begin_tick`: `execute` may run before the policy answers (a
        lockstep runner overlaps the simulator with the policy call that way)."""
        return self.config.delay > 0

    def execute(self) -> None:
        """Pop this tick's action and command the robot (the first half of `end_tick`)."""
        if self._asking and not self.acts_before_answer:
            raise RuntimeError(f"tick {self.t}: the request of this tick was neither answered nor failed")
        self._fresh = self.step.act(self.buffer.pop(), self._fresh)

    def advance(self) -> bool:
        """Close the tick (the second half of `end_tick`): True once the episode is over."""
        if self._asking:
            raise RuntimeError(f"tick {self.t}: the request of this tick was neither answered nor failed")
        self.t += 1
        cfg, robot = self.config, self.robot
        done = getattr(robot, "done", False)  # a worker-hosted env's step is waited for here
        info = getattr(robot, "info", None) or {}
        early = self.watch.update(info, self.t)
        stopped = cfg.stop_on_done and done
        if stopped or self.t >= cfg.max_steps:
            self.finished = True
            if info.get("is_success"):
                self.end_reason = "success"
            elif stopped and not getattr(robot, "truncated", False) and self.t < cfg.max_steps:
                self.end_reason = info.get("hopeless") or "stopped"  # a robot that stops itself may say why
            else:
                self.end_reason = "time_limit"
        elif cfg.early_end and early is not None:
            self.finished, self.end_reason = True, early
        return self.finished

    def result(self) -> RunResult:
        return self.step.result(requests=self.requests, failures=self.failures,
                                control_period=float(getattr(self.robot, "control_period", 0.02)),
                                outages=self._outage.outages, reconnects=self._outage.reconnects,
                                end_reason=self.end_reason, would_end=self.watch.would_end,
                                longest_stall=self.watch.longest_stall if self.watch.tracks else None,
                                progress_steps=list(self.watch.progress_steps))


def run_simulated(
    policy: Any,
    robot: Any,
    buffer: ActionBuffer,
    *,
    config: EpisodeConfig | None = None,
    safety: SafetyLayer | None = None,
    on_tick: Callable[[int], None] | None = None,
) -> RunResult:
    """Drive `robot` with `policy` through `buffer` in simulated time (deterministic).

    At tick t: a chunk due now is checked and integrated; if none is in flight and the buffer wants
    one, the policy is asked (with the pending prefix and the estimated delay when the buffer uses
    RTC) and its answer is due at t + delay; then one action is popped, passed through the safety
    layer (or the last safe action held) and executed. `on_tick(t)` runs first each tick (tests use
    it to kill and restart a server). `config.buffer` and `config.max_delta` are not read here:
    the caller passes the built `buffer` and `safety` (`run_episode` builds them from the config).
    """
    episode = SimulatedEpisode(robot, buffer, config=config, safety=safety, action_dim=policy_action_dim(policy))
    while not episode.finished:
        if on_tick is not None:
            on_tick(episode.t)
        request = episode.begin_tick()
        if request is not None:
            try:
                chunk = policy.predict_chunk(request.observation, prefix=request.prefix, delay=request.delay,
                                             indicator=request.indicator)
            except LOSS_ERRORS as exc:
                episode.fail(exc)
            else:
                episode.answer(chunk)
        episode.end_tick()
    return episode.result()


def start_episode(policy: Any, robot: Any, config: EpisodeConfig | None = None) -> SimulatedEpisode:
    """A `SimulatedEpisode` on an already reset `robot` with a fresh buffer and safety layer (as `run_episode`)."""
    cfg = config or EpisodeConfig()
    buffer, safety = _fresh_buffer_and_safety(policy, robot, cfg)
    return SimulatedEpisode(robot, buffer, config=cfg, safety=safety, action_dim=policy_action_dim(policy))


def _fresh_buffer_and_safety(policy: Any, robot: Any, cfg: EpisodeConfig) -> tuple[ActionBuffer, SafetyLayer]:
    """A new buffer of the configured strategy and a safety layer with no held action."""
    return make_buffer(cfg.buffer, **cfg.buffer_params), robot_safety(robot, policy_action_dim(policy), cfg.max_delta)


def run_episode(policy: Any, robot: Any, config: EpisodeConfig | None = None, *,
                on_tick: Callable[[int], None] | None = None) -> RunResult:
    """One simulated-time episode of `policy` on an already reset `robot`, as `config` says.

    A fresh buffer and a fresh safety layer (no held action from an earlier episode) are built
    for every episode, so episodes with the same seeds execute the same actions in every job.
    """
    cfg = config or EpisodeConfig()
    buffer, safety = _fresh_buffer_and_safety(policy, robot, cfg)
    return run_simulated(policy, robot, buffer, config=cfg, safety=safety, on_tick=on_tick)


# -- the same episode N-wide ---------------------------------------------------------------------
# A trial's time goes into the policy: an asynchronous buffer asks for a chunk at every tick, and
# one small flow-matching call costs far more in per-call overhead than in arithmetic. So the
# trials of a run share the policy: a pool of robots advances one tick at a time, and every
# episode that wants a chunk at that tick is answered by ONE batched call
# (`FlowPolicyAdapter.predict_chunks`). When a trial ends, its robot is reset to the next trial's
# seed and rejoins the pool, so the batch stays full until the last trials. Each robot runs its
# own `SimulatedEpisode` (its own buffer, latency queue and safety layer: the per-tick code of
# `run_simulated`) and draws its sampling noise from its own generator seeded with the trial seed
# (`noise_stream(seed)`, what `reseed(seed)` gives the one-at-a-time loop). A row's chunk does not
# depend on which other rows share the call, so a pool of one and a pool of many give the same
# records for the same seeds.

Answer = np.ndarray | BaseException
"""A chunk for a request, or the error (one of `LOSS_ERRORS`) that made the policy unreachable."""


def noise_streams(policy: Any, seeds: Sequence[int]) -> list[Any] | None:
    """One noise generator per trial seed when the policy can batch with private streams, else None."""
    make = getattr(policy, "noise_stream", None)
    if not callable(make) or not callable(getattr(policy, "predict_chunks", None)):
        return None
    return [make(s) for s in seeds]


def answer_requests(policy: Any, requests: Sequence[ChunkRequest], streams: Sequence[Any] | None) -> list[Answer]:
    """Answer every request of one tick: one `predict_chunks` call per indicator when the policy
    batches (it always does with one indicator per run), else `predict_chunk` row by row."""
    answers: list[Answer | None] = [None] * len(requests)
    if streams is not None:
        by_indicator: dict[Any, list[int]] = {}
        for i, req in enumerate(requests):
            by_indicator.setdefault(req.indicator, []).append(i)
        for indicator, rows in by_indicator.items():
            try:
                chunks = policy.predict_chunks([requests[i].observation for i in rows],
                                               prefixes=[requests[i].prefix for i in rows],
                                               delays=[requests[i].delay for i in rows], indicator=indicator,
                                               generators=[streams[i] for i in rows])
            except LOSS_ERRORS as exc:
                for i in rows:
                    answers[i] = exc
            else:
                for i, chunk in zip(rows, chunks):
                    answers[i] = chunk
        return answers  # type: ignore[return-value]
    for i, req in enumerate(requests):
        try:
            answers[i] = np.asarray(policy.predict_chunk(req.observation, prefix=req.prefix, delay=req.delay,
                                                         indicator=req.indicator))
        except LOSS_ERRORS as exc:
            answers[i] = exc
    return answers  # type: ignore[return-value]


def run_lockstep(policy: Any, robots: Sequence[Any], seeds: Sequence[int], config: EpisodeConfig,
                 on_result: Callable[[int, RunResult], None], *, reset: Callable[[Any, int], Any],
                 dispatch: Callable[[], None] | None = None) -> None:
    """Run one episode per seed on a pool of `robots`, all advancing one tick at a time.

    `reset(robot, index)` prepares a pool robot for trial `index` (the env reset with
    `seeds[index]`) and returns the robot that trial runs on (the same one, or a wrapper such as
    a video recorder); each finished trial is handed to `on_result(index, result)` in the order
    trials finish. A robot whose trial ended takes the next trial at once, so up to `len(robots)`
    trials share each policy call.

    `dispatch`: the robots' envs live in worker processes (`chi0.sim.robot.HostedSimRobot`, whose
    `act` only queues the step); `dispatch()` sends the queued steps, which then run in the workers
    while this process goes on. With an injected delay a tick's action does not depend on its
    answer (it lands `delay` ticks later), so the actions are executed and dispatched BEFORE the
    policy call and the simulator overlaps it; without delay, right after it.
    """
    if not robots:
        raise ValueError("run_lockstep: needs at least one robot")
    queue = list(range(len(seeds)))[::-1]  # pop() takes the lowest index first
    slots: list[tuple[int, SimulatedEpisode, Any] | None] = [None] * len(robots)
    batched = noise_streams(policy, []) is not None

    def start(slot: int) -> None:
        while queue:
            index = queue.pop()
            robot = reset(robots[slot], index)
            episode = start_episode(policy, robot, config)
            if not episode.finished:
                streams = noise_streams(policy, [seeds[index]]) if batched else None
                slots[slot] = (index, episode, None if streams is None else streams[0])
                return
            on_result(index, episode.result())  # max_steps 0: nothing to run
        slots[slot] = None

    for slot in range(len(robots)):
        start(slot)
    early = dispatch is not None and config.delay > 0

    def execute(live: list[tuple[int, Any]]) -> None:
        for _, (_, episode, _) in live:
            episode.execute()
        if dispatch is not None:
            dispatch()

    while any(s is not None for s in slots):
        live = [(s, slot) for s, slot in enumerate(slots) if slot is not None]
        asks: list[tuple[int, ChunkRequest]] = []
        for s, (_, episode, _) in live:
            request = episode.begin_tick()
            if request is not None:
                asks.append((s, request))
        if early:
            execute(live)
        if asks:
            streams = [slots[s][2] for s, _ in asks] if batched else None  # type: ignore[index]
            for (s, _), answer in zip(asks, answer_requests(policy, [r for _, r in asks], streams)):
                episode = slots[s][1]  # type: ignore[index]
                if isinstance(answer, BaseException):
                    episode.fail(answer)
                else:
                    episode.answer(answer)
        if not early:
            execute(live)
        for s, (index, episode, _) in live:
            if episode.advance():  # reads whether the robot is done: waits for its step
                on_result(index, episode.result())
                start(s)
