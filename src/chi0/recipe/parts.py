"""How the pillars are wired together: training, simulated evaluation and the deploy runner.

Pillars never import one another; jobs that need several of them (the recipe, DAgger
evidence, standard DAgger collection, Model Arithmetic's simulated check) get these composed
parts from here: a `train_fn`, an `eval_fn`, a `runner`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chi0.advantage.model import load_estimator
from chi0.dagger.evidence import run_dagger_evidence, write_evidence_report
from chi0.deploy.buffers import make_buffer
from chi0.deploy.episode import EpisodeConfig, noise_streams, robot_safety, run_episode, run_lockstep
from chi0.deploy.jobs import load_any_policy
from chi0.deploy.runtime import AsyncRuntime
from chi0.deploy.serve.inference_process import HoldOnLossBuffer
from chi0.eval.records import read_records
from chi0.eval.sim import SimTrialConfig, run_sim_trials
from chi0.eval.summary import summarise_records
from chi0.train import TrainConfig, train_policy
from chi0.utils import summary_line, write_result


def make_deploy_runner(buffer: str = "smoothing", delay: int = 0, max_delta: float | None = 0.2,
                       request_every: int | None = None) -> Callable[[Any, Any, int], Any]:
    """The deploy episode as a DAgger `PolicyRunner`: `(policy, robot, max_steps) -> RunResult`.

    `request_every`: control ticks between policy requests (None = back-to-back, as `chi0 deploy`).
    """
    def run(policy: Any, robot: Any, max_steps: int) -> Any:
        return run_episode(policy, robot, EpisodeConfig(buffer=buffer, delay=delay, max_steps=max_steps,
                                                        request_every=request_every, max_delta=max_delta))

    return run


class LockstepCells:
    """A `compare_buffers` cell runner: a cell's episodes in lockstep (`chi0.deploy.episode.run_lockstep`),
    one batched policy call per request tick, on up to `batch` robots built once and reused by every
    cell. The same results as one episode at a time (per-trial noise streams; tested), at a fraction
    of the cost: an env built per episode and a policy call per row dominated the buffers table."""

    def __init__(self, batch: int = SimTrialConfig.batch) -> None:
        self.batch = max(1, int(batch))
        self.robots: list[Any] = []

    def __call__(self, policy: Any, config: EpisodeConfig, seeds: list[int],
                 make_robot: Callable[[int], Any]) -> list[Any]:
        if noise_streams(policy, []) is None:
            raise TypeError(f"{type(policy).__name__}: lockstep cells need a policy that batches with per-trial "
                            "noise streams (predict_chunks + noise_stream); run compare_buffers without run_cell")
        while len(self.robots) < min(self.batch, len(seeds)):
            self.robots.append(make_robot(seeds[len(self.robots)]))
        results: dict[int, Any] = {}

        def reset(robot: Any, index: int) -> Any:
            robot.reset(seed=seeds[index])
            return robot

        run_lockstep(policy, self.robots[:len(seeds)], seeds, config, results.__setitem__, reset=reset)
        return [results[i] for i in range(len(seeds))]

    def close(self) -> None:
        for robot in self.robots:
            robot.close()
        self.robots = []


def make_wallclock_runner(buffer: str = "smoothing", max_delta: float | None = 0.05, rate: float | None = None,
                          inference_rate: float | None = None) -> Callable[[Any, Any, int], Any]:
    """The wall-clock deploy runtime as a DAgger `PolicyRunner` for a real robot (human DAgger)."""

    def run(policy: Any, robot: Any, max_steps: int) -> Any:
        safety = robot_safety(robot, policy.metadata.action_dim, max_delta)
        buf: Any = make_buffer(buffer)
        if hasattr(policy, "lost"):  # child-process inference: hold the moment it dies
            buf = HoldOnLossBuffer(buf, policy.lost)
        return AsyncRuntime(policy, robot, buf, safety=safety, rate_hz=rate,
                            inference_rate_hz=inference_rate).run(max_steps=max_steps)

    return run


def estimator_advantage_fn(path: str | Path) -> Callable[[Any, Any], float]:
    """A Stage Advantage estimator folder as DAgger's `advantage_fn(obs_then, obs_now) -> float`: the
    progress it predicts between two live observations (the stage, unknown online, is taken from a
    `stage_index` in the observation when there is one, else 0)."""
    model = load_estimator(path).eval()
    cfg = model.config

    def side(obs: Any) -> dict[str, Any]:
        missing = [k for k in (*cfg.state_keys, *cfg.camera_keys) if k not in obs]
        if missing:
            raise KeyError(f"--estimator {path}: the robot's observation has no {missing}")
        state = np.concatenate([np.asarray(obs[k], np.float32).reshape(-1) for k in cfg.state_keys])
        out: dict[str, Any] = {"state": torch.from_numpy(state)[None]}
        for cam in cfg.camera_keys:
            out[f"images.{cam}"] = torch.from_numpy(np.ascontiguousarray(obs[cam]))[None]
        return out

    @torch.no_grad()
    def advantage(then: Any, now: Any) -> float:
        stage = float(np.asarray(now.get("stage_index", 0)).reshape(-1)[0]) / cfg.num_stages
        return float(model.advantage(side(then), side(now), torch.tensor([stage]))[0])

    return advantage


def train_checkpoint(dataset: str | Path, out: str | Path, config: Any) -> Path:
    """Train the built-in policy unless `out` already holds a finished checkpoint (resume)."""
    out = Path(out)
    if (out / "config.json").is_file() and (out / "model.safetensors").is_file():
        return out
    return Path(train_policy(dataset, out, config).checkpoint)


def sim_eval_fn(task: str, *, trials: int, seed: int, buffer: str = "smoothing", latency: int = 0,
                max_steps: int | None = None) -> Callable[[Path, Path], dict[str, Any]]:
    """Simulated trials of a checkpoint as Model Arithmetic's `eval_fn(checkpoint, records) -> summary`.

    A rerun starts the trials afresh (the records file is replaced)."""
    def eval_fn(checkpoint: Path, records: Path) -> dict[str, Any]:
        if records.exists():
            records.unlink()
        run_sim_trials(checkpoint, records, SimTrialConfig(task=task, trials=trials, seed=seed, buffer=buffer,
                                                           latency=latency, max_steps=max_steps))
        return summarise_records(records)

    return eval_fn


def default_evidence_parts(*, train_steps: int = 2000, trials: int = 10, buffer: str = "smoothing",
                           seed: int = 0, request_every: int | None = 10) -> dict[str, Any]:
    """The built-in trainer, the simulated evaluation and the deploy runtime, as DAgger evidence needs them."""
    def train_fn(dataset: Path, out: Path) -> Path:
        return train_checkpoint(dataset, out, TrainConfig(steps=train_steps, seed=seed))

    def eval_fn(ckpt: Path, task: str, perturbations: Any, out: Path) -> dict[str, Any]:
        # Trial seeds 1000·seed + i: runs with different seeds start from different initial states.
        records = out / "trials.jsonl"
        if records.exists():
            if len(read_records(records)) == trials:  # a finished evaluation of this work folder: reuse
                return summarise_records(records)
            records.unlink()
        run_sim_trials(ckpt, records, SimTrialConfig(task=task, trials=trials, buffer=buffer, seed=1000 * seed,
                                                       perturbations=perturbations, request_every=request_every))
        return summarise_records(records)

    return {"train_fn": train_fn, "eval_fn": eval_fn, "load_policy": lambda p: load_any_policy(str(p), seed=seed),
            "runner": make_deploy_runner(buffer, request_every=request_every)}


def run_dagger_evidence_seeds(demos: str | Path, work: str | Path, seeds: list[int], config: Any,
                              **parts_options: Any) -> dict[str, Any]:
    """DAgger evidence repeated over training seeds, with every arm's trials pooled.

    Seed `s` trains with seed `s`, evaluates from trial seeds `1000·s + i` and collects DAgger data
    from seed `config.seed + 100000·s`, in `work/seed_<s>` (a single seed: in `work`); the pooled table (`work/dagger_evidence.*`) sums
    the trials of all seeds, so its standard errors cover training-seed and trial variation.
    """
    work = Path(work)
    if len(seeds) == 1:
        cfg = dataclasses.replace(config, seed=config.seed + 100_000 * seeds[0])
        return run_dagger_evidence(demos, work, config=cfg, **default_evidence_parts(seed=seeds[0], **parts_options))
    runs = []
    for s in seeds:
        cfg = dataclasses.replace(config, seed=config.seed + 100_000 * s)
        runs.append(run_dagger_evidence(demos, work / f"seed_{s}", config=cfg,
                                        **default_evidence_parts(seed=s, **parts_options)))
    result = pool_evidence_runs(runs)
    result["per_seed"] = [str(work / f"seed_{s}" / "dagger_evidence.json") for s in seeds]
    result["seeds"] = list(seeds)
    write_result(work / "dagger_evidence.json", "dagger.evidence", result)
    write_evidence_report(result, work)
    task = result["task"]
    print(summary_line("dagger.evidence.pooled", task=task, seeds=",".join(map(str, seeds)),
                       **{f"{a}_sr": round(row[task]["success_rate"]["mean"], 1) for a, row in result["arms"].items()},
                       report=str(work / "dagger_evidence.md")))
    return result


def pool_evidence_runs(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One evidence table from several runs (`run_dagger_evidence` results): each arm's trials of
    every run pooled per evaluated task, frame counts averaged (per-run counts kept)."""
    first = runs[0]
    arms: dict[str, Any] = {}
    for arm, row in first["arms"].items():
        pooled: dict[str, Any] = {"frames": round(sum(r["arms"][arm]["frames"] for r in runs) / len(runs)),
                                  "frames_per_run": [r["arms"][arm]["frames"] for r in runs]}
        for task in (t for t, v in row.items() if isinstance(v, dict)):
            pooled[task] = summarise_records([r["arms"][arm][task]["records"] for r in runs])
        arms[arm] = pooled
    counts = ("heuristic_added_frames", "standard_added_frames", "standard_episodes", "standard_expert_frames")
    return {"task": first["task"], "perturbations": first["perturbations"],
            "demo_episodes": first["demo_episodes"], "demo_frames": first["demo_frames"],
            **{k: round(sum(r[k] for r in runs) / len(runs)) for k in counts if all(k in r for r in runs)},
            "arms": arms, "runs": len(runs)}
