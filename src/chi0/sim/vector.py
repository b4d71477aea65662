"""Parallel rollouts over processes, with a batched (vector) interface.

The sim knows no policy: `rollout` takes a callable that maps a batch of observations to a
batch of actions, and runs one env per worker process, each episode with its own seed (so
results do not depend on the number of workers). `make_vector_env` gives a standard
gymnasium `AsyncVectorEnv` for code that wants that interface instead.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from chi0.sim.env import AlohaSimEnv
from chi0.sim.expert import Expert
from chi0.sim.operators import OPERATOR_TIME_FACTOR, Operator, assign_operators, parse_mixture
from chi0.sim.tasks import TASK_PROMPTS, get_task, make_env, make_expert
from chi0.utils.gl import ensure_headless_gl

ActFn = Callable[[dict[str, np.ndarray], np.ndarray], np.ndarray]


@dataclass
class EpisodeResult:
    episode: int
    seed: int
    success: bool
    score: int
    retries: int
    steps: int
    milestones: list[str] = field(default_factory=list)
    failure_state: str | None = None
    operator: str | None = None  # the operator profile that drove the expert (None: the flawless expert)
    operator_log: dict[str, Any] = field(default_factory=dict)  # what it did: speed, pauses, drops, ...

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _expert_episode(env: AlohaSimEnv, seed: int, options: dict[str, Any] | None,
                    operator: str | None) -> tuple[dict[str, Any], int, dict[str, Any]]:
    """One whole episode of the expert (driven by `operator`, if any, as `sim collect` does):
    (last info, steps, the operator's log)."""
    env.reset(seed=seed, options=options)
    actor: Expert | Operator = make_expert(env)
    if operator is not None:
        actor = Operator(actor, operator, seed=seed)
    steps = 0
    while True:
        _, _, term, trunc, info = env.step(actor.act())
        steps += 1
        if term or trunc:
            break
    return info, steps, actor.log.to_info() if isinstance(actor, Operator) else {}


def _worker(conn: Any, env_kwargs: dict[str, Any]) -> None:
    env = make_env(**env_kwargs)
    try:
        while True:
            cmd, arg = conn.recv()
            if cmd == "reset":
                seed, options = arg
                conn.send(env.reset(seed=seed, options=options))
            elif cmd == "step":
                conn.send(env.step(arg))
            elif cmd == "expert_episode":
                conn.send(_expert_episode(env, *arg))
            elif cmd == "close":
                break
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass
    finally:
        env.close()
        conn.close()


def _stop_workers(conns: list[Any], procs: list[Any]) -> None:
    """Ask every worker to close its envs and exit; terminate one that does not within 5 s."""
    for c in conns:
        with contextlib.suppress(BrokenPipeError, OSError):
            c.send(("close", None))
    for p in procs:
        p.join(timeout=5)
        if p.is_alive():
            p.terminate()


def _host(conn: Any, env_kwargs: dict[str, Any], count: int) -> None:
    """A worker process hosting `count` envs; each message steps or resets several of them at once.

    Replies carry exactly what `env.reset` / `env.step` returned, so a caller that replays them
    sees what the env would have given it in its own process.
    """
    envs = [make_env(**env_kwargs) for _ in range(count)]
    try:
        while True:
            cmd, arg = conn.recv()
            if cmd == "step":  # [(env, action)] -> [(obs, reward, terminated, truncated, info)]
                conn.send([envs[i].step(action) for i, action in arg])
            elif cmd == "reset":  # (env, seed, options) -> (obs, info)
                i, seed, options = arg
                conn.send(envs[i].reset(seed=seed, options=options))
            elif cmd == "spaces":
                conn.send((envs[0].action_space, dict(getattr(envs[0], "metadata", {}) or {})))
            elif cmd == "close":
                break
    except (EOFError, BrokenPipeError, KeyboardInterrupt):
        pass
    finally:
        for env in envs:
            env.close()
        conn.close()


class EnvHosts:
    """`n_envs` envs spread over `workers` spawned processes, stepped in bulk without waiting.

    `step_async(env, action)` only queues; `dispatch()` sends every worker its queued steps at
    once (they run in parallel, while the caller does other work, e.g. the policy call); `result(env)`
    waits for that env's reply. Env `k` lives in worker `k % workers`.
    """

    def __init__(self, task: str, n_envs: int, workers: int, **env_kwargs: Any) -> None:
        if n_envs < 1 or workers < 1:
            raise ValueError(f"EnvHosts: need n_envs >= 1 and workers >= 1, got {n_envs}, {workers}")
        kwargs = {"task": task, **env_kwargs}
        self.workers = min(workers, n_envs)
        if kwargs.get("obs") == "pixels":
            ensure_headless_gl()  # children inherit the GL choice
        ctx = mp.get_context("spawn")
        self.conns: list[Any] = []
        self.procs: list[Any] = []
        for w in range(self.workers):
            parent, child = ctx.Pipe()
            count = len(range(w, n_envs, self.workers))
            proc = ctx.Process(target=_host, args=(child, kwargs, count), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        self.n_envs = n_envs
        self._queued: list[list[tuple[int, np.ndarray]]] = [[] for _ in range(self.workers)]
        self._queued_envs: list[list[int]] = [[] for _ in range(self.workers)]
        self._in_flight: list[list[list[int]]] = [[] for _ in range(self.workers)]  # envs of each sent message
        self._replies: dict[int, Any] = {}
        try:
            self.conns[0].send(("spaces", None))
            self.action_space, self.metadata = self._recv(0)
        except BaseException:
            self.close()  # the other workers must not wait for commands forever
            raise

    def _where(self, env: int) -> tuple[int, int]:
        return env % self.workers, env // self.workers

    def _recv(self, w: int) -> Any:
        try:
            return self.conns[w].recv()
        except EOFError:
            raise RuntimeError(f"env worker {w} (pid {self.procs[w].pid}) died; exit code "
                               f"{self.procs[w].exitcode}") from None

    def reset(self, env: int, seed: int | None, options: dict[str, Any] | None) -> Any:
        """Reset one env now (a step of it still pending is collected and dropped first)."""
        self.result(env)
        w, local = self._where(env)
        self._drain(w)  # replies arrive in order: none may be outstanding before the reset's
        self.conns[w].send(("reset", (local, seed, options)))
        return self._recv(w)

    def step_async(self, env: int, action: np.ndarray) -> None:
        w, local = self._where(env)
        self._queued[w].append((local, action))
        self._queued_envs[w].append(env)

    def dispatch(self) -> None:
        """Send every worker the steps queued for it; they run while this process goes on."""
        for w, queued in enumerate(self._queued):
            if queued:
                self.conns[w].send(("step", queued))
                self._in_flight[w].append(self._queued_envs[w])
                self._queued[w], self._queued_envs[w] = [], []

    def _drain(self, w: int, until: int | None = None) -> None:
        """Receive worker `w`'s outstanding replies in order (stop once `until`'s has arrived)."""
        while self._in_flight[w]:
            envs = self._in_flight[w].pop(0)
            for e, reply in zip(envs, self._recv(w)):
                self._replies[e] = reply
            if until is not None and until in envs:
                return

    def result(self, env: int) -> Any | None:
        """The reply to `env`'s last step (None if it has none pending); waits for its worker."""
        if env in self._replies:
            return self._replies.pop(env)
        w, _ = self._where(env)
        if env in self._queued_envs[w]:
            self.dispatch()
        if not any(env in envs for envs in self._in_flight[w]):
            return None
        self._drain(w, until=env)
        return self._replies.pop(env)

    def alive(self) -> bool:
        """Every worker still runs and nothing is outstanding (safe to hand to the next run)."""
        return (bool(self.procs) and all(p.is_alive() for p in self.procs) and not self._replies
                and not any(self._queued) and not any(self._in_flight))

    def close(self) -> None:
        _stop_workers(self.conns, self.procs)
        self.conns, self.procs = [], []


class _Local:
    """Same protocol as a worker, in this process (num_workers=0)."""

    def __init__(self, env_kwargs: dict[str, Any]) -> None:
        self.env = make_env(**env_kwargs)
        self._reply: Any = None

    def send(self, msg: tuple[str, Any]) -> None:
        cmd, arg = msg
        if cmd == "reset":
            self._reply = self.env.reset(seed=arg[0], options=arg[1])
        elif cmd == "step":
            self._reply = self.env.step(arg)
        elif cmd == "expert_episode":
            self._reply = _expert_episode(self.env, *arg)
        elif cmd == "close":
            self.env.close()

    def recv(self) -> Any:
        return self._reply


class SimPool:
    """`num_workers` environments in worker processes (0 = one env in this process)."""

    def __init__(self, task: str, num_workers: int = 2, **env_kwargs: Any) -> None:
        kwargs = {"task": task, **env_kwargs}

        make_env(**kwargs).close()  # fail fast here on bad arguments, not inside a worker
        self.conns: list[Any] = []
        self.procs: list[Any] = []
        if num_workers <= 0:
            self.conns = [_Local(kwargs)]
            return
        if kwargs.get("obs") == "pixels":
            ensure_headless_gl()
        ctx = mp.get_context("spawn")
        for _ in range(num_workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_worker, args=(child, kwargs), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)

    @property
    def size(self) -> int:
        return len(self.conns)

    def close(self) -> None:
        _stop_workers(self.conns, self.procs)
        self.conns, self.procs = [], []

    def __enter__(self) -> SimPool:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _options(failure: str | None) -> dict[str, Any] | None:
    return {"failure_state": failure} if failure else None


def _failures(failure_state: str | Sequence[str] | None, n: int) -> list[str | None]:
    if failure_state is None or isinstance(failure_state, str):
        return [failure_state] * n
    names = list(failure_state)
    return [names[i % len(names)] for i in range(n)]


def rollout(task: str, act_fn: ActFn, seeds: Sequence[int], *, num_workers: int = 2,
            failure_state: str | Sequence[str] | None = None,
            on_episode_start: Callable[[int, int], None] | None = None, **env_kwargs: Any) -> list[EpisodeResult]:
    """Run one episode per seed; `act_fn(obs_batch, slots) -> actions [B, 14]`.

    `obs_batch` stacks the observations of the B envs that are still running (keys as in a
    single env, leading dimension B) and adds `task`: B copies of the task's language
    instruction (`TASK_PROMPTS`), as LeRobot observations carry it; `slots` [B] says which env slot each row is, so a
    policy can keep per-slot state (e.g. an action-chunk buffer). `on_episode_start(slot,
    episode)` is called whenever a slot starts a new episode. Results come back in seed order.
    """
    prompt = TASK_PROMPTS[get_task(task).name]
    seeds = [int(s) for s in seeds]
    failures = _failures(failure_state, len(seeds))
    results: list[EpisodeResult | None] = [None] * len(seeds)
    with SimPool(task, num_workers, **env_kwargs) as pool:
        queue = list(range(len(seeds)))
        running: dict[int, tuple[int, dict[str, np.ndarray], int]] = {}  # slot -> (episode, obs, steps)

        def start(slot: int) -> None:
            ep = queue.pop(0)
            pool.conns[slot].send(("reset", (seeds[ep], _options(failures[ep]))))
            obs, _ = pool.conns[slot].recv()
            if on_episode_start is not None:
                on_episode_start(slot, ep)
            running[slot] = (ep, obs, 0)

        for slot in range(pool.size):
            if queue:
                start(slot)
        while running:
            slots = np.array(sorted(running))
            batch: dict[str, Any] = {k: np.stack([running[s][1][k] for s in slots])
                                     for k in running[int(slots[0])][1]}
            batch["task"] = [prompt] * len(slots)
            actions = np.asarray(act_fn(batch, slots), dtype=np.float32)
            if actions.shape != (len(slots), 14):
                raise ValueError(f"rollout: act_fn returned shape {actions.shape}, expected ({len(slots)}, 14)")
            for row, s in enumerate(slots):
                pool.conns[int(s)].send(("step", actions[row]))
            for s in slots:
                s = int(s)
                obs, _, term, trunc, info = pool.conns[s].recv()
                ep, _, steps = running[s]
                steps += 1
                if term or trunc:
                    results[ep] = EpisodeResult(ep, seeds[ep], bool(info["is_success"]), int(info["score"]),
                                                int(info["retries"]), steps, list(info["milestones"]), failures[ep])
                    del running[s]
                    if queue:
                        start(s)
                else:
                    running[s] = (ep, obs, steps)
    return [r for r in results if r is not None]


def expert_rollouts(task: str, seeds: Sequence[int], *, num_workers: int = 2,
                    failure_state: str | Sequence[str] | None = None,
                    operators: str | Mapping[str, float] | None = None, **env_kwargs: Any) -> list[EpisodeResult]:
    """The scripted expert on each seed, episodes simulated entirely inside the workers.

    `operators` ("better:0.3,okay:0.4,worse:0.3", as `chi0 sim collect --operators`): each episode is
    driven by an operator profile, assigned over the seeds in the mixture's proportions and seeded
    by the episode seed, exactly as collection assigns them; without an explicit `max_steps` the
    episodes get the task's operator limit (`TaskSpec.operator_limit`: operators are slower).
    """
    seeds = [int(s) for s in seeds]
    failures = _failures(failure_state, len(seeds))
    mixture = parse_mixture(operators)
    profiles: list[str | None] = list(assign_operators(mixture, len(seeds))) if mixture else [None] * len(seeds)
    if mixture and env_kwargs.get("max_steps") is None:
        env_kwargs["max_steps"] = get_task(task).operator_limit(OPERATOR_TIME_FACTOR)
    results: list[EpisodeResult | None] = [None] * len(seeds)
    with SimPool(task, num_workers, **env_kwargs) as pool:
        queue = list(range(len(seeds)))
        busy: dict[int, int] = {}
        while queue or busy:
            for slot in range(pool.size):
                if slot not in busy and queue:
                    ep = queue.pop(0)
                    pool.conns[slot].send(("expert_episode", (seeds[ep], _options(failures[ep]), profiles[ep])))
                    busy[slot] = ep
            if num_workers <= 0:
                ready = list(busy)
            else:
                ready = [s for s in busy if pool.conns[s].poll(0.01)]
            for slot in ready:
                info, steps, log = pool.conns[slot].recv()
                ep = busy.pop(slot)
                results[ep] = EpisodeResult(ep, seeds[ep], bool(info["is_success"]), int(info["score"]),
                                            int(info["retries"]), steps, list(info["milestones"]), failures[ep],
                                            profiles[ep], log)
    return [r for r in results if r is not None]


def make_vector_env(task: str, num_envs: int = 2, **env_kwargs: Any) -> Any:
    """A gymnasium `AsyncVectorEnv` of `num_envs` copies of the task (standard autoreset)."""
    import gymnasium as gym

    return gym.vector.AsyncVectorEnv([lambda: make_env(task, **env_kwargs) for _ in range(num_envs)],
                                     context="spawn")
