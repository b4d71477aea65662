"""Simulated robots whose environments step in worker processes, for batched trials.

`chi0.deploy.episode.run_lockstep` calls the policy once per tick for every environment; the
environments themselves are the other half of a trial's time (about 1 ms per control step). With
`env_workers` > 0, `run_sim_trials` spreads its lockstep environments over that many spawned
processes (`chi0.sim.vector.EnvHosts`) and drives each through a `HostedSimRobot`: `act` only
queues the step, the runner sends every queued step at once, and with an injected delay that
happens before the policy call, so the workers simulate while the policy computes.

`HostedSimRobot` is `chi0.sim.robot`'s (a `SimRobot` whose env lives in a worker), so the records
are the same as in-process.
Whether workers pay depends on the machine: `auto_env_workers` keeps in-process stepping where it
measured faster (see docs/eval.md "Batched trials").
"""

from __future__ import annotations

import atexit
import os
from typing import Any

from chi0.sim.robot import HostedSimRobot
from chi0.sim.vector import EnvHosts

__all__ = ["MIN_ENVS_PER_WORKER", "MIN_ENV_STEPS", "auto_env_workers", "close_shared_hosts",
           "hosted_robots", "shared_hosts"]

MIN_ENVS_PER_WORKER = 4
"""Below this many environments per worker the pipe round trips cost more than the stepping saves."""
MIN_ENV_STEPS = 20_000
"""Below this many simulated steps (about 20 s in-process) starting workers costs more than they save."""


def auto_env_workers(n_envs: int, *, delay: int = 8, env_steps: int = 1 << 30, video: bool = False) -> int:
    """Worker processes for `n_envs` lockstep environments by default: 0 (in-process) unless they can pay.

    Workers only pay on cores nobody else is using, with enough environments to share and a run
    long enough to earn back their start (each imports chi0.sim and torch: seconds). So: in-process
    on one core; inside a backend task worker (the recipe's shards already fill every core); for
    filmed trials (the camera renders in this process); below `MIN_ENVS_PER_WORKER` envs per
    worker; below `MIN_ENV_STEPS` simulated steps (`env_steps`: trials × step limit); and when other
    work leaves no core free (the 1-minute load average, less this process's own 1). With an injected delay one worker already overlaps
    the simulator with the policy call; without one, only two or more can help.
    """
    cores = os.cpu_count() or 1
    if video or cores < 2 or os.environ.get("CHI0_TASK_WORKER") == "1" or env_steps < MIN_ENV_STEPS:
        return 0
    others = max(0.0, os.getloadavg()[0] - 1.0)  # the load average counts this process too
    free = int(cores - others + 1e-9)
    workers = min(free, cores, n_envs // MIN_ENVS_PER_WORKER)
    return workers if workers >= (1 if delay > 0 else 2) else 0


_shared: dict[str, Any] = {"key": None, "hosts": None}


def shared_hosts(task: str, n_envs: int, workers: int, env_kwargs: dict[str, Any]) -> EnvHosts:
    """The `EnvHosts` of the last call with the same settings, else new ones (the old ones closed).

    Starting workers costs seconds, so consecutive runs in one process (benchmark rounds, a
    sweep of variants) reuse them; every trial resets its env with its own seed, as the
    in-process runner reuses its envs from trial to trial.
    """
    key = repr((task, n_envs, workers, sorted(env_kwargs.items())))
    if _shared["key"] != key or not _shared["hosts"].alive():
        close_shared_hosts()
        _shared.update(key=key, hosts=EnvHosts(task, n_envs, workers, **env_kwargs))
    return _shared["hosts"]


def close_shared_hosts() -> None:
    if _shared["hosts"] is not None:
        _shared["hosts"].close()
    _shared.update(key=None, hosts=None)


atexit.register(close_shared_hosts)


def hosted_robots(task: str, n_envs: int, workers: int, env_kwargs: dict[str, Any], *, seed: int | None
                  ) -> tuple[EnvHosts, list[HostedSimRobot]]:
    """`n_envs` hosted robots over `workers` processes, envs made with `make_env(task, **env_kwargs)`
    (`shared_hosts`: kept for the next run with the same settings)."""
    hosts = shared_hosts(task, n_envs, workers, env_kwargs)
    return hosts, [HostedSimRobot(hosts, i, task, seed=seed) for i in range(n_envs)]
