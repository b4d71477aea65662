"""Benchmark of simulated trials: trials/s batched (`chi0.deploy.episode.run_lockstep`), in-process and with env workers, vs one at a time,
and against the simulator-bound ceiling. Prints ONE JSON line.

Three runners evaluate the same policy (the recipe's default `PolicyConfig`, untrained weights
seeded 0: speed depends on the architecture, not on the weights) with the same settings (the
recipe's evaluation: smoothing buffer, injected delay 8 ticks, a request every 10 ticks, state
observations, the task's episode limit) in this process: `sequential` (one trial at a time),
`inprocess` (`--batch` envs in lockstep, stepped here) and `workers` (the same, the envs stepped in
`--env-workers` processes, `chi0.eval.env_workers`). Rounds interleave the runners, so a machine
shared with other work slows them alike. `speedup` is the ratio of total trials/s (wall clock) of
the runner `run_sim_trials` picks by default here (`auto_env_workers`) over `sequential`;
`speedup_cpu_time` the same ratio in CPU time of this process and its env workers (what contention
from other processes does not inflate). `workers_vs_inprocess` compares the two batched runners;
`load` is the 1-minute load average before and after. The records of the trials every runner ran
(the first `--sequential-trials` seeds) are compared too, and `same_records` says whether they are
identical.

`ceiling_fraction` (target >= 0.7, docs/eval.md): trials/s of the default runner over trials/s of the
same episodes replayed with their recorded actions and no policy — each trial's env reset with its
seed, its executed actions stepped one after another in this process (`replay`). It says how much
of the simulator's own speed evaluation keeps once the policy is in the loop. `replay_same` says
whether every replayed episode ended as its record says (success, steps): the replay is the same
episodes. Trials end early where they can no longer succeed (the default), in both.
`ceiling_fraction_rounds` is the same ratio round by round (each run and its replay back to back) and
`ceiling_fraction_median` their median: two rounds a minute apart have differed by a fifth on this machine,
so read the pooled figure beside the spread.

    .venv/bin/python benchmarks/bench_eval.py                          # 3 rounds, 32 batched + 4 sequential trials each
    .venv/bin/python benchmarks/bench_eval.py --rounds 1 --batch 16 --request-every 0   # back-to-back requests
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import statistics
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path


def _policy(seed: int, overrides: dict):
    import torch

    from chi0.policy import FlowMatchingPolicy, PolicyConfig, unit_stats
    from chi0.policy.adapter import FlowPolicyAdapter

    torch.manual_seed(seed)
    stats = unit_stats(14)
    return FlowPolicyAdapter(FlowMatchingPolicy(PolicyConfig(**overrides), stats=stats), seed=seed)


def _policy_name(overrides: dict) -> dict:
    """Which policy was measured: `PolicyConfig()` at this checkout (with `--policy-config`)."""
    from chi0.policy import PolicyConfig

    cfg = PolicyConfig(**overrides)
    return {k: v for k, v in asdict(cfg).items() if isinstance(v, int | float | str | bool | None)}


def _cpu_seconds() -> float:
    """CPU time of this process, its finished children, and the env workers still alive (kept between
    runs by `chi0.eval.env_workers.shared_hosts`, so not yet counted as finished children; Linux /proc)."""
    from chi0.eval import env_workers

    t = os.times()
    total = t.user + t.system + t.children_user + t.children_system
    hosts = env_workers._shared["hosts"]
    for proc in (hosts.procs if hosts is not None else []):
        try:
            fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime
    return total


def _replay(task: str, episodes: list[tuple[int, object]], env_kwargs: dict) -> tuple[float, float, list]:
    """Step each (seed, actions) episode's env from its seed's initial state with the recorded actions:
    (wall s, CPU s, [(success, steps)]) — the simulator alone, what no runner can beat in this process."""
    from chi0.sim import make_env

    env = make_env(task, **env_kwargs)
    outcomes = []
    t0, c0 = time.perf_counter(), _cpu_seconds()
    for seed, actions in episodes:
        _, info = env.reset(seed=seed)
        steps = 0
        for a in actions:
            _, _, terminated, truncated, info = env.step(a)
            steps += 1
            if terminated or truncated:
                break
        outcomes.append((bool(info["is_success"]), steps))
    wall, cpu = time.perf_counter() - t0, _cpu_seconds() - c0
    env.close()
    return wall, cpu, outcomes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="transfer_cube")
    ap.add_argument("--buffer", default="smoothing")
    ap.add_argument("--latency", type=int, default=8)
    ap.add_argument("--request-every", type=int, default=10, help="0: back-to-back requests")
    ap.add_argument("--batch", type=int, default=32, help="batched trials per round (= environments in lockstep)")
    ap.add_argument("--sequential-trials", type=int, default=4, help="one-at-a-time trials per round")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--max-steps", type=int, default=None, help="episode limit (default: the task's)")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (1: small models run fastest on one thread; 2 oversubscribe a shared 2-core box)")
    ap.add_argument("--env-workers", type=int, default=2, help="processes of the `workers` runner")
    ap.add_argument("--policy-config", type=json.loads, default={}, metavar="JSON",
                    help='PolicyConfig fields to change from the default, e.g. \'{"action_patch": 1}\'')
    args = ap.parse_args(argv)

    os.environ.setdefault("CHI0_NO_PROGRESS", "1")
    import torch

    from chi0.eval.env_workers import auto_env_workers
    from chi0.eval.records import read_records
    from chi0.eval.sim import SimTrialConfig, run_sim_trials

    torch.set_num_threads(args.threads)
    policy = _policy(0, args.policy_config)
    base = dict(task=args.task, buffer=args.buffer, latency=args.latency, seed=0, obs="state",
                request_every=args.request_every or None, max_steps=args.max_steps)
    modes = {"inprocess": dict(batch=args.batch, env_workers=0),
             "workers": dict(batch=args.batch, env_workers=args.env_workers),
             "sequential": dict(batch=1)}
    times = dict.fromkeys(modes, 0.0)
    cpu = dict.fromkeys(modes, 0.0)
    counts = dict.fromkeys(modes, 0)
    steps = dict.fromkeys(modes, 0)
    same = True
    replay_time = replay_cpu = 0.0
    replay_count = 0
    replay_same = True
    per_round: list[float] = []  # the default runner's rate over its replay's, measured back to back
    load_before = os.getloadavg()[0]
    limit = args.max_steps or 400  # transfer_cube's and handover_bin's episode limit
    default = ("workers" if auto_env_workers(args.batch, delay=args.latency, env_steps=args.batch * limit)
               else "inprocess")
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = list(modes)[r % len(modes):] + list(modes)[:r % len(modes)]
            for mode in order:
                n = args.sequential_trials if mode == "sequential" else args.batch
                cfg = SimTrialConfig(trials=n, **modes[mode], **base)
                out = Path(tmp) / f"{mode}-{r}.jsonl"
                executed: dict[int, object] = {}

                def keep(index: int, result, executed=executed) -> None:
                    executed[index] = result.actions
                t0, c0 = time.perf_counter(), _cpu_seconds()
                with contextlib.redirect_stdout(sys.stderr):  # stdout carries the one JSON line only
                    run_sim_trials(policy, out, cfg, on_trial=keep if mode == default else None)
                run_s = time.perf_counter() - t0
                times[mode] += run_s
                cpu[mode] += _cpu_seconds() - c0
                counts[mode] += n
                records = read_records(out)
                steps[mode] += sum(int(rec.extra["steps"]) for rec in records)
                if mode == default:  # the ceiling: the same episodes, recorded actions, no policy
                    env_kwargs = {"obs": "state", **({"max_steps": args.max_steps} if args.max_steps else {})}
                    wall, used, outcomes = _replay(args.task, [(rec.seed, executed[i]) for i, rec in
                                                               enumerate(records)], env_kwargs)
                    replay_time += wall
                    replay_cpu += used
                    per_round.append(wall / run_s)  # (n / run_s) / (n / wall)
                    replay_count += len(records)
                    replay_same &= outcomes == [(rec.success, int(rec.extra["steps"])) for rec in records]
            k = args.sequential_trials
            single = [asdict(x) for x in read_records(Path(tmp) / f"sequential-{r}.jsonl")]
            for mode in ("inprocess", "workers"):
                same &= [asdict(x) for x in read_records(Path(tmp) / f"{mode}-{r}.jsonl")][:k] == single[:k]
    rate = {m: counts[m] / times[m] for m in times}
    cpu_rate = {m: counts[m] / cpu[m] for m in cpu}
    ceiling = replay_count / replay_time
    ceiling_cpu = replay_count / replay_cpu
    line = {
        "bench": "eval",
        "task": args.task, "buffer": args.buffer, "latency": args.latency,
        "request_every": args.request_every or None, "batch": args.batch, "rounds": args.rounds,
        "threads": args.threads, "env_workers": args.env_workers, "cpus": os.cpu_count(),
        "load": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "trials": counts, "mean_steps": {m: steps[m] / max(1, counts[m]) for m in steps},
        "trials_per_s": {m: round(v, 4) for m, v in rate.items()},
        "cpu_trials_per_s": {m: round(v, 4) for m, v in cpu_rate.items()},
        "default_runner": default,
        "speedup": round(rate[default] / rate["sequential"], 2),
        "speedup_cpu_time": round(cpu_rate[default] / cpu_rate["sequential"], 2),
        "speedup_inprocess": round(rate["inprocess"] / rate["sequential"], 2),
        "speedup_workers": round(rate["workers"] / rate["sequential"], 2),
        "workers_vs_inprocess": round(rate["workers"] / rate["inprocess"], 2),
        "workers_vs_inprocess_cpu_time": round(cpu_rate["workers"] / cpu_rate["inprocess"], 2),
        "ceiling_trials_per_s": round(ceiling, 4),
        "ceiling_fraction": round(rate[default] / ceiling, 3),
        # the same ratio round by round (the run and its replay back to back): how far the machine drifts
        "ceiling_fraction_rounds": [round(x, 3) for x in per_round],
        "ceiling_fraction_median": round(statistics.median(per_round), 3),
        "ceiling_fraction_cpu_time": round(cpu_rate[default] / ceiling_cpu, 3),
        "target_ceiling_fraction": 0.7,
        "policy": _policy_name(args.policy_config),
        "same_records": bool(same),
        "replay_same": bool(replay_same),
    }
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
