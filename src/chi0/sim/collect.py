"""Expert demonstrations -> LeRobot v3.0 dataset (`chi0 sim collect`).

Episodes are simulated in worker processes (one env + expert each) and written in seed order
by the parent through `chi0.data.create_dataset`, so the dataset is the same whatever the
number of workers. Each episode records what open-loop replay needs: the exact initial
physics state and the commanded actions.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from chi0.data import create_dataset
from chi0.data.progress import progress_labels, stage_column_specs
from chi0.keys import ACTION_KEY, ENV_KEY, STATE_KEY, camera_key
from chi0.sim.expert import Expert
from chi0.sim.model import CONTROL_HZ
from chi0.sim.operators import OPERATOR_TIME_FACTOR, OPERATORS, Operator, assign_operators, parse_mixture
from chi0.sim.perturb import as_perturbations
from chi0.sim.stages import ground_truth_stages
from chi0.sim.tasks import (
    FAILURE_STATES,
    NUM_STAGES,
    TASK_PROMPTS,
    get_family,
    get_task,
    make_env,
    make_expert,
)
from chi0.utils import progress, write_result
from chi0.utils.backend import BACKENDS, make_backend, values
from chi0.utils.gl import ensure_headless_gl

JOINT_NAMES = [f"{side}_{j}" for side in ("left", "right") for j in
               ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate", "gripper")]



@dataclass(frozen=True)
class CollectConfig:
    """What to collect. `failure_state` names one of FAILURE_STATES[task] or "all" (cycled).

    `extra_steps_after_success`: frames recorded after the success step (the expert keeps acting),
    so an episode shows the settled outcome and replays robustly.
    """

    task: str = "transfer_cube"
    episodes: int = 10
    obs: str = "state"
    init: str = "default"
    seed: int = 0
    failure_state: str | None = None
    perturbations: dict[str, Any] | None = None
    image_size: tuple[int, int] = (96, 128)
    cameras: tuple[str, ...] = ("top",)
    max_steps: int | None = None
    workers: int = 1
    backend: str = "local"
    """Where episodes are simulated: "local" (a process pool of `workers`) or "ray" (`chi0.utils.backend`)."""
    address: str | None = None
    """Ray cluster HOST:PORT (backend "ray"); None starts a local Ray instance."""
    only_success: bool = False
    video_codec: str = "av1"
    extra_steps_after_success: int = 10
    overwrite: bool = False
    privileged: bool = False
    """obs="pixels": also record observation.environment_state (simulator-only object poses)."""
    operators: str | dict[str, float] | None = None
    """Operator mixture, e.g. "better:0.3,okay:0.4,worse:0.3" (chi0.sim.operators); None: the flawless expert."""
    keep_failures: bool | None = None
    """Write failed episodes too. None: yes for the flawless expert (unless `only_success`), no with operators."""
    env_kwargs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:  # a CollectConfig that exists is a valid one (chi0.utils.config)
        spec = get_task(self.task)
        parse_mixture(self.operators)
        if self.episodes < 1:
            raise ValueError(f"episodes={self.episodes}: expected >= 1")
        if self.workers < 1:
            raise ValueError(f"workers={self.workers}: expected >= 1")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend={self.backend!r}: expected one of {', '.join(BACKENDS)}")
        if self.address is not None and self.backend != "ray":
            raise ValueError(f"--address {self.address}: only meaningful with --backend ray")
        if self.failure_state not in (None, "all") and self.failure_state not in FAILURE_STATES[spec.name]:
            raise KeyError(f"unknown failure state {self.failure_state!r} for task {self.task}; expected "
                           f"'all' or one of {', '.join(FAILURE_STATES[spec.name])}")
        as_perturbations(self.perturbations)


def writes_failures(config: CollectConfig) -> bool:
    if config.keep_failures is not None:
        return bool(config.keep_failures)
    return not config.only_success and not parse_mixture(config.operators)


def episode_operator(config: CollectConfig, i: int) -> str | None:
    mixture = parse_mixture(config.operators)
    return assign_operators(mixture, config.episodes)[i] if mixture else None


def episode_max_steps(config: CollectConfig) -> int | None:
    """Operators are slower than the expert: without an explicit limit they get twice the task's."""
    if config.max_steps is not None or not parse_mixture(config.operators):
        return config.max_steps
    return get_task(config.task).operator_limit(OPERATOR_TIME_FACTOR)


def episode_failure(config: CollectConfig, i: int) -> str | None:
    if config.failure_state == "all":
        names = FAILURE_STATES[config.task]
        return names[i % len(names)]
    return config.failure_state


def run_episode(config: CollectConfig, i: int) -> dict[str, Any]:
    """Simulate episode `i` (seed = config.seed + i) with the expert; return its arrays and metadata."""
    env = make_env(config.task, obs=config.obs, init=config.init, perturbations=config.perturbations,
                   image_size=config.image_size, cameras=config.cameras, max_steps=episode_max_steps(config),
                   privileged=config.privileged, **config.env_kwargs)
    seed = config.seed + i
    failure = episode_failure(config, i)
    obs, info = env.reset(seed=seed, options={"failure_state": failure} if failure else None)
    initial = env.get_state()
    operator_name = episode_operator(config, i)
    expert: Expert | Operator = make_expert(env)
    if operator_name is not None:
        expert = Operator(expert, operator_name, seed=seed)
    frames: dict[str, list[np.ndarray]] = {k: [] for k in obs}
    frames[ACTION_KEY] = []
    stages: list[int] = []
    drops: list[tuple[int, str]] = []
    extra = 0
    while True:
        action = expert.act()
        for k, v in obs.items():
            frames[k].append(v)
        frames[ACTION_KEY].append(action)
        stages.append(expert.stage)
        obs, _, terminated, truncated, info = env.step(action)
        drops.extend((len(stages) - 1, obj) for obj in info["drops"])
        if terminated and info["is_success"] and extra < config.extra_steps_after_success:  # not a diverged one
            extra += 1
            if env.step_count < env.max_steps:
                continue
        if terminated or truncated:
            break
    env.close()
    stage_index, segments = ground_truth_stages(stages, drops)
    stage_prog, time_prog = progress_labels(stage_index, NUM_STAGES[config.task])
    operator_info: dict[str, Any] = expert.log.to_info() if isinstance(expert, Operator) else {}
    if operator_info:
        frames["operator_index"] = [np.int64(OPERATORS.index(operator_name))] * len(stages)
    return {
        "index": i,
        "arrays": {k: np.stack(v) for k, v in frames.items()},
        "stage_index": stage_index,
        "stage_progress_gt": stage_prog,
        "progress_gt": time_prog,
        "info": {
            "success": bool(info["is_success"]), "score": int(info["score"]),
            "milestones": list(info["milestones"]), "retries": int(info["retries"]), "seed": int(seed),
            "stage_segments": [seg.to_dict() for seg in segments],
            "stage_regressions": sum(1 for seg in segments if seg.reason),
            "sim_diverged": bool(env.diverged),  # MuJoCo reset a blown-up state: the episode ends there
            "sim_task": config.task, "sim_init": config.init, "sim_failure_state": failure or "",
            "sim_obs": config.obs, "sim_privileged": bool(env.exposes_environment_state and config.obs == "pixels"),
            "sim_perturbations": str(as_perturbations(config.perturbations).to_dict())
            if as_perturbations(config.perturbations).active else "",
            "sim_initial_qpos": initial["qpos"].tolist(), "sim_initial_qvel": initial["qvel"].tolist(),
            "sim_initial_ctrl": initial["ctrl"].tolist(),
            "sim_initial_qacc_warmstart": initial["qacc_warmstart"].tolist(),
            "seconds": len(stages) / CONTROL_HZ, **operator_info,
        },
    }


def operator_table(results: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Per operator profile: episodes, success rate, mean episode seconds, retries, drops."""
    table: dict[str, dict[str, float]] = {}
    for name in OPERATORS:
        rows = [r for r in results if r.get("operator") == name]
        if rows:
            table[name] = {"episodes": len(rows), "success_rate": float(np.mean([r["success"] for r in rows])),
                           "mean_seconds": float(np.mean([r["seconds"] for r in rows])),
                           "mean_retries": float(np.mean([r["retries"] for r in rows])),
                           "mean_drops": float(np.mean([r["operator_drops"] for r in rows]))}
    return table


def features_for(config: CollectConfig) -> dict[str, dict[str, Any]]:
    env_names = list(get_family(config.task).state_names)  # object poses, or the towel's cloth descriptor
    feats: dict[str, dict[str, Any]] = {
        STATE_KEY: {"dtype": "float32", "shape": [14], "names": JOINT_NAMES},
        ENV_KEY: {"dtype": "float32", "shape": [len(env_names)], "names": env_names},
        ACTION_KEY: {"dtype": "float32", "shape": [14], "names": JOINT_NAMES},
        **stage_column_specs(),
    }
    if config.obs == "pixels" and not config.privileged:
        del feats[ENV_KEY]  # honest pixels: cameras, joints, prompt
    if parse_mixture(config.operators):
        # robomimic-style mask: which operator profile made the frame (index into OPERATORS)
        feats["operator_index"] = {"dtype": "int64", "shape": [1], "names": None}
    if config.obs == "pixels":
        h, w = config.image_size
        for cam in config.cameras:
            feats[camera_key(cam)] = {"dtype": "video", "shape": [h, w, 3],
                                                  "names": ["height", "width", "channels"]}
    return feats


def _worker(args: tuple[CollectConfig, int]) -> dict[str, Any]:
    config, i = args
    return run_episode(config, i)


def iter_episodes(config: CollectConfig) -> Iterator[dict[str, Any]]:
    """Episodes in index order, simulated in `config.workers` processes (or as Ray tasks)."""
    jobs = [(config, i) for i in range(config.episodes)]
    if config.backend == "ray":
        # rounds of a few tasks per worker: episodes stream to the writer instead of piling up in memory
        runner = make_backend("ray", address=config.address, workers=config.workers)
        per_round = 4 * config.workers
        for start in range(0, len(jobs), per_round):
            yield from values(runner.run(run_episode, jobs[start:start + per_round], retries=1))
        return
    if config.workers == 1:
        for job in jobs:
            yield _worker(job)
        return
    if config.obs == "pixels":
        ensure_headless_gl()  # children inherit the backend choice
    ctx = mp.get_context("spawn")  # MuJoCo/GL state must not be forked
    with ctx.Pool(config.workers) as pool:
        yield from pool.imap(_worker, jobs)


def collect(out: str | os.PathLike[str], config: CollectConfig) -> dict[str, Any]:
    """Collect `config.episodes` expert episodes into a new LeRobot v3.0 dataset at `out`.

    Returns (and writes to `<out>/meta/chi0_collect.json`) the job result: success rate, mean
    score, retries, frames, and the config.
    """
    if config.backend == "ray":  # Ray missing or its address silent: fail before the dataset exists
        make_backend("ray", address=config.address, workers=config.workers)
    out = Path(out)
    t0 = time.perf_counter()
    writer = create_dataset(out, fps=CONTROL_HZ, features=features_for(config), robot_type="aloha",
                            video_codec=config.video_codec, overwrite=config.overwrite)
    prompt = TASK_PROMPTS[config.task]
    results = []
    kept = 0
    write_failures = writes_failures(config)
    try:
        for ep in progress(iter_episodes(config), desc=f"collect {config.task}", total=config.episodes,
                           unit="episode"):
            results.append(ep["info"])
            if not ep["info"]["success"] and not write_failures:
                continue
            arrays = ep["arrays"]
            for t in range(len(arrays[ACTION_KEY])):
                frame = {k: v[t] for k, v in arrays.items()}
                frame["stage_index"] = ep["stage_index"][t]
                frame["stage_progress_gt"] = ep["stage_progress_gt"][t]
                frame["progress_gt"] = ep["progress_gt"][t]
                frame["task"] = prompt
                writer.add_frame(frame)
            writer.save_episode(ep["info"])
            kept += 1
        if kept == 0:
            raise ValueError(f"{out}: no episode to write (all {len(results)} failed and failed episodes are not "
                             "kept; pass keep_failures / --keep-failures)")
        root = writer.finalize()
    except BaseException:
        writer.abort()
        raise
    elapsed = time.perf_counter() - t0
    n = len(results)
    summary = {
        "dataset": str(root), "task": config.task, "episodes": n, "episodes_written": kept,
        "success_rate": sum(r["success"] for r in results) / n,
        "mean_score": float(np.mean([r["score"] for r in results])),
        "mean_retries": float(np.mean([r["retries"] for r in results])),
        "obs": config.obs, "privileged": bool(config.privileged and config.obs == "pixels"),
        "seconds": elapsed, "config": {k: v for k, v in asdict(config).items() if k != "env_kwargs"},
    }
    if parse_mixture(config.operators):
        summary["operators"] = operator_table(results)
    write_result(root / "meta" / "chi0_collect.json", "sim.collect", summary)
    return summary
