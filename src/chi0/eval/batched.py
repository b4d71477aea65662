"""Batched simulated trials: many environments in lockstep, one policy call per request tick.

A trial's time goes into the policy: an asynchronous buffer asks for a chunk at every tick, and
one small flow-matching call costs far more in per-call overhead than in arithmetic. So the
trials of a run share the policy: a pool of environments (one `SimRobot` each) advances one tick
at a time, and every environment that wants a chunk at that tick is answered by ONE batched call
(`FlowPolicyAdapter.predict_chunks`). When a trial ends, its environment is reset to the next
trial's seed and rejoins the pool, so the batch stays full until the last trials.

Each environment runs its own `chi0.deploy.episode.SimulatedEpisode` — its own buffer, latency
queue and safety layer, the same per-tick code as the one-at-a-time loop — and draws its
sampling noise from its own generator seeded with the trial seed (`noise_stream(seed)`, what
`reseed(seed)` gives the one-at-a-time loop). A row's chunk does not depend on which other rows
share the call, so batched and one-at-a-time runs give the same records for the same seeds.

Environments are stepped in-process, one after another, or in worker processes
(`chi0.eval.env_workers`, `dispatch` below), where their steps overlap the policy call. Workers do
not lower a trial's CPU cost, they spread it over free cores, so by default they are used only
where cores are free; benchmarks/bench_eval.py measures all three runners and docs/eval.md says
where the time goes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from chi0.deploy.episode import (
    LOSS_ERRORS,
    ChunkRequest,
    EpisodeConfig,
    RunResult,
    SimulatedEpisode,
    start_episode,
)

__all__ = ["answer_requests", "noise_streams", "run_lockstep"]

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

    `dispatch`: the robots' envs live in worker processes (`chi0.eval.env_workers`) whose `act`
    only queues the step; `dispatch()` sends the queued steps, which then run in the workers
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
