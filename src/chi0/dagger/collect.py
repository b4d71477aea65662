"""DAgger collection in simulation: heuristic (failure-state starts) and standard (policy + expert).

* **Heuristic DAgger** resets the benchmark into each designed failure state of its library
  (`chi0.sim.FAILURE_STATES[task]`, round-robin) and records the scripted expert recovering from
  it; only recoveries that reach success are kept (the rest are discarded). No policy runs.
* **Standard DAgger** runs a policy through the deployment runtime (an injected `runner`, so this
  pillar never imports the deploy pillar; `chi0 dagger collect` wires `chi0.deploy`), watches it
  with a `FailureDetector`, interrupts it, and lets the expert take over from that exact state. The
  policy's frames are labelled `intervention = 0`, the expert's `1`; both are saved.

Every episode goes through `EpisodeRecorder`, so each finished episode is durable before the next
starts.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from chi0.dagger.detect import AdvantageFn, DetectorConfig, FailureDetector
from chi0.dagger.recorder import EpisodeRecorder, features_from_observation
from chi0.data.progress import STAGE_COLUMNS, progress_labels, stage_column_specs
from chi0.keys import ACTION_KEY, camera_name
from chi0.observation import ObservationError, conversions
from chi0.utils import get_logger, progress, summary_line, write_result
from chi0.utils.config import coerce

log = get_logger(__name__)

MODES = ("heuristic", "standard")

PolicyRunner = Callable[[Any, Any, int], Any]
"""`runner(policy, robot, max_steps)`: drive `robot` with `policy` until `robot.done` or max_steps."""


@dataclass(frozen=True)
class DaggerCollectConfig:
    """What DAgger collects. Defaults give a small pixel dataset of the sim benchmark's ALOHA task.

    (`chi0.sim.collect.CollectConfig` is the other collection: expert demonstrations.)"""

    task: str = "transfer_cube"
    mode: str = "heuristic"
    episodes: int = 10
    seed: int = 0
    prompt: str | None = None
    """Task string stored with every frame (default: the prompt `chi0 sim collect` gives the demonstrations)."""
    obs: str = "pixels"
    cameras: tuple[str, ...] = ("top",)
    image_size: tuple[int, int] = (96, 128)
    image_dtype: str = "video"
    video_codec: str = "h264"
    perturbations: dict[str, Any] | None = None
    init: str = "default"
    failure_states: tuple[str, ...] | None = None
    """Heuristic mode: which library states to start from (default: all of the task's)."""
    max_policy_steps: int | None = None
    max_expert_steps: int | None = None
    """Step budgets of the policy part and of the expert part (None: the task's episode length each)."""
    keep_failed: bool = False
    """Keep episodes whose expert part did not reach success (default: discard them)."""
    only_interventions: bool = False
    """Standard mode: save only episodes in which the expert took over."""
    label_stages: bool = True
    """Record `stage_index` (the scene's stage), `stage_progress_gt` and `progress_gt` (DESIGN.md's
    formula over the episode) like the simulator's demonstrations, so the datasets merge."""
    detector: DetectorConfig = field(default_factory=DetectorConfig)

    def __post_init__(self) -> None:  # validated when built (chi0.utils.config); the failure-state library
        # check stays in `collect`: it needs the optional [sim] extra
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r}: expected one of {MODES}")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got {self.episodes}")
        coerce(self, "cameras", tuple(self.cameras))
        coerce(self, "image_size", tuple(int(v) for v in self.image_size))
        if self.failure_states is not None:
            coerce(self, "failure_states", tuple(self.failure_states))


@dataclass
class CollectResult:
    out: Path
    mode: str
    episodes_attempted: int = 0
    episodes_saved: int = 0
    episodes_discarded: int = 0
    frames: int = 0
    policy_frames: int = 0
    expert_frames: int = 0
    interventions: int = 0
    policy_successes: int = 0
    expert_successes: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    failure_states: dict[str, int] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        d = asdict(self)
        d["out"] = str(self.out)
        d["intervention_frame_ratio"] = self.expert_frames / self.frames if self.frames else 0.0
        return d


# ---------------------------------------------------------------------------------------------


def _sim():
    """The benchmark, loaded on first use: it is the optional [sim] extra, and the detectors, recorder
    and events of this pillar (real-robot DAgger) must import without it. chi0.sim picks a headless
    GL backend itself before MuJoCo loads."""
    import chi0.sim as sim  # optional [sim] extra (see docstring)

    return sim


def _budgets(cfg: DaggerCollectConfig) -> tuple[int, int]:
    from chi0.sim.tasks import get_task  # optional [sim] extra (see _sim)

    default = int(get_task(cfg.task).max_steps)
    return (cfg.max_policy_steps or default), (cfg.max_expert_steps or default)


def make_sim_env(cfg: DaggerCollectConfig, cameras: tuple[str, ...] | None = None) -> Any:
    sim = _sim()
    policy_steps, expert_steps = _budgets(cfg)
    return sim.make_env(cfg.task, obs=cfg.obs, init=cfg.init, perturbations=cfg.perturbations, seed=cfg.seed,
                        image_size=cfg.image_size, cameras=cameras or cfg.cameras,
                        max_steps=policy_steps + expert_steps)




def _label_progress(ep: _Episode, task: str) -> None:
    """Progress ground truth for the whole episode, with the simulator's own formula."""
    from chi0.sim.stages import ground_truth_stages  # in here: importing chi0.sim picks the GL backend

    # the scene's stage flickers with contacts: debounce it, keep only drop-explained regressions
    stages, _ = ground_truth_stages(ep.stages, ep.drops)
    if "stage_index" in ep.recorder.features:
        ep.recorder.set_column("stage_index", stages)
    within, prog = progress_labels(stages, int(_sim().NUM_STAGES[task]))
    ep.recorder.set_column("stage_progress_gt", within)
    ep.recorder.set_column("progress_gt", prog)


def _frame(obs: Mapping[str, Any], action: np.ndarray, intervention: int, prompt: str,
           keys: list[str]) -> dict[str, Any]:
    frame = {k: obs[k] for k in keys}
    frame[ACTION_KEY] = np.asarray(action, dtype=np.float32)
    frame["intervention"] = np.int64(intervention)
    frame["task"] = prompt
    return frame


class _Episode:
    """One DAgger episode on the benchmark's sim robot (`chi0.sim.robot.SimRobot`, the one sim adapter,
    whose `env`, `info`, `done`, `reset` and `observe` it shows as its own): every step records its
    (observation, action) pair with the intervention label (0 policy, 1 expert), the scene's raw
    stage and the drops the env reports."""

    def __init__(self, env: Any, recorder: EpisodeRecorder, prompt: str, task: str) -> None:
        from chi0.sim.robot import SimRobot  # optional [sim] extra (see _sim)

        self.robot = SimRobot(task, env=env, seed=None, prompt=prompt)
        self.prompt = prompt
        self.recorder = recorder
        self.keys = [k for k in recorder.features if k.startswith("observation.")]
        self.counts = {0: 0, 1: 0}
        self.stages: list[int] = []
        self.drops: list[tuple[int, str]] = []  # (frame, object) landings reported by the env

    def __getattr__(self, name: str) -> Any:  # only for names not found on the episode itself
        if name == "robot":  # not set yet (a copy being built): no recursion
            raise AttributeError(name)
        return getattr(self.robot, name)

    @property
    def obs(self) -> dict[str, Any]:
        """The env's latest observation as it returned it (no task added)."""
        return self.robot.last_obs

    def step(self, action: np.ndarray, intervention: int) -> None:
        frame = _frame(self.obs, action, intervention, self.prompt, self.keys)
        # the detector's raw reading: `_label_progress` cleans it with hindsight, which the live
        # (debounced, hence lagging) `info["stage"]` cannot match
        stage = int(self.info.get("stage_raw", self.info.get("stage", 0)) or 0)
        self.stages.append(stage)
        for name in STAGE_COLUMNS:
            if name in self.recorder.features:
                frame[name] = stage if name == "stage_index" else 0.0  # progress filled in at save time
        self.recorder.add_frame(frame)
        self.counts[intervention] += 1
        self.robot.act(action)
        self.drops.extend((len(self.stages) - 1, obj) for obj in self.info.get("drops", ()))

    def run_expert(self, max_steps: int) -> bool:
        """Let the scripted expert act from the current state until success, time-out or `max_steps`."""
        expert = _sim().make_expert(self.env)
        expert.reset()
        for _ in range(max_steps):
            if self.done:
                break
            self.step(expert.act(), 1)
        return bool(self.info.get("is_success", False))


class InterruptibleRobot:
    """The deploy runtime's `Robot` view of a recorded episode: `act` records a policy frame and
    feeds the failure detector; once it fires, `done` turns true and the runtime stops. Everything
    else (`control_period`, `action_limits`, `observe`, `info`, `env`) is the episode's own."""

    def __init__(self, episode: _Episode, detector: FailureDetector) -> None:
        self.episode = episode
        self.detector = detector
        self.interrupted: str | None = None

    def __getattr__(self, name: str) -> Any:  # only for names not found on the view itself
        if name == "episode":  # not set yet (a copy being built): no recursion
            raise AttributeError(name)
        return getattr(self.episode, name)

    def act(self, action: np.ndarray) -> None:
        if self.done:
            return
        self.episode.step(np.asarray(action, dtype=np.float32), 0)
        if not self.episode.done:
            self.interrupted = self.detector.update(self.episode.obs, self.episode.info)

    @property
    def done(self) -> bool:
        return self.episode.done or self.interrupted is not None


def check_policy_matches(policy: Any, env: Any, task: str) -> None:
    """A policy whose action (or state) size differs from the task's cannot drive it: say so."""
    meta = getattr(policy, "metadata", None)
    if meta is None:
        raise TypeError(f"policy {type(policy).__name__} has no 'metadata' (expected chi0.policy.Policy)")
    need = int(env.action_space.shape[0])
    if int(meta.action_dim) != need:
        raise ValueError(f"policy action_dim is {meta.action_dim}, task {task!r} needs {need} "
                         f"([left 6 joints, left gripper, right 6 joints, right gripper])")
    # what the env will observe (zeros of each observation space), through the checks a server or
    # the checkpoint adapter runs on it: a state of another size, or a camera the env lacks, fails here
    sample = {key: np.zeros(space.shape, space.dtype) for key, space in env.observation_space.items()}
    try:
        conversions(sample, state_dim=getattr(meta, "state_dim", None), cameras=tuple(getattr(meta, "cameras", ()) or ()))
    except ObservationError as exc:
        raise ValueError(f"task {task!r} does not observe what the policy reads: {exc}") from None


def _policy_cameras(policy: Any, cfg: DaggerCollectConfig) -> tuple[str, ...]:
    cams = tuple(getattr(getattr(policy, "metadata", None), "cameras", ()) or ())
    short = tuple(camera_name(c) for c in cams)
    return tuple(dict.fromkeys(short + tuple(cfg.cameras)))


def collect(out: str | os.PathLike[str], config: DaggerCollectConfig | None = None, *, policy: Any = None,
            runner: PolicyRunner | None = None, advantage_fn: AdvantageFn | None = None,
            on_episode: Callable[[dict[str, Any]], None] | None = None) -> CollectResult:
    """Collect `config.episodes` DAgger episodes into the dataset at `out` (appended if it exists).

    Heuristic mode needs nothing else; standard mode needs `policy` (a `chi0.policy.Policy`) and
    `runner` (see `PolicyRunner`). Writes `<out>.dagger.json` and prints one summary line.
    """
    cfg = config or DaggerCollectConfig()
    out = Path(out)
    sim = _sim()
    if cfg.mode == "standard":
        if policy is None or runner is None:
            raise ValueError("standard DAgger needs a policy (--policy CKPT) and a runner (the deploy runtime)")
        meta = getattr(policy, "metadata", None)
        shape = (getattr(meta, "extra", None) or {}).get("image_shape")
        if shape and len(shape) == 3 and cfg.obs == "pixels":  # CHW the policy was trained on
            cfg = replace(cfg, image_size=(int(shape[1]), int(shape[2])))
        env = make_sim_env(cfg, _policy_cameras(policy, cfg) if cfg.obs == "pixels" else None)
        check_policy_matches(policy, env, cfg.task)
    else:
        env = make_sim_env(cfg)
        library = tuple(sim.FAILURE_STATES[cfg.task])
        states = tuple(cfg.failure_states) if cfg.failure_states else library
        unknown = [s for s in states if s not in library]
        if unknown or not states:
            raise KeyError(f"failure states {unknown or list(states)} are not in the {cfg.task!r} library "
                           f"{list(library)}")
    policy_steps, expert_steps = _budgets(cfg)
    prompt = cfg.prompt or sim.task_prompt(cfg.task)
    first_obs, _ = env.reset(seed=cfg.seed)
    features = features_from_observation(first_obs, int(env.action_space.shape[0]), image_dtype=cfg.image_dtype,
                                         extra=stage_column_specs() if cfg.label_stages else None)
    fps = round(float(env.metadata.get("render_fps", 50)))
    recorder = EpisodeRecorder(out, fps=fps, features=features, robot_type="aloha", video_codec=cfg.video_codec)
    result = CollectResult(out=out, mode=cfg.mode)
    reasons: Counter[str] = Counter()
    starts: Counter[str] = Counter()
    bar = progress(range(cfg.episodes), desc=f"dagger {cfg.mode}", unit="episode")
    try:
        for i in bar:
            ep = _Episode(env, recorder, prompt, cfg.task)
            seed = cfg.seed + i
            info: dict[str, Any] = {"dagger_mode": cfg.mode, "seed": seed}
            if cfg.mode == "heuristic":
                name = states[i % len(states)]
                ep.reset(seed, {"failure_state": name})
                starts[name] += 1
                ok = ep.run_expert(expert_steps)
                info.update(failure_state=name, expert_success=ok)
                keep = ok or cfg.keep_failed
                intervened = True
                if ok:
                    result.expert_successes += 1
            else:
                ep.reset(seed)
                detector = FailureDetector(cfg.detector, advantage_fn=advantage_fn)
                robot = InterruptibleRobot(ep, detector)
                runner(policy, robot, policy_steps)
                policy_ok = bool(ep.info.get("is_success", False))
                reason = robot.interrupted or (None if policy_ok or ep.done else "step_budget")
                intervened = reason is not None and not ep.done
                ok = policy_ok
                if intervened:
                    reasons[str(reason)] += 1
                    ok = ep.run_expert(expert_steps)
                    if ok:
                        result.expert_successes += 1
                elif policy_ok:
                    result.policy_successes += 1
                info.update(interrupted=bool(intervened), interrupt_reason=reason or "",
                            policy_success=policy_ok)
                keep = (intervened or not cfg.only_interventions) and (ok or cfg.keep_failed or not intervened)
            info.update(success=bool(ep.info.get("is_success", False)), score=float(ep.info.get("score", 0.0)),
                        retries=int(ep.info.get("retries", 0)), policy_frames=ep.counts[0],
                        expert_frames=ep.counts[1])
            result.episodes_attempted += 1
            if keep and recorder.frames_in_episode:
                if cfg.label_stages:
                    _label_progress(ep, cfg.task)
                n = recorder.save(info)
                result.episodes_saved += 1
                result.frames += n
                result.policy_frames += ep.counts[0]
                result.expert_frames += ep.counts[1]
                result.interventions += int(intervened and ep.counts[1] > 0)
            else:
                recorder.discard()
                result.episodes_discarded += 1
            if on_episode is not None:
                on_episode({**info, "saved": bool(keep)})
            bar.set_postfix(saved=result.episodes_saved, interventions=result.interventions)
    finally:
        bar.close()
        env.close()
    result.reasons = dict(reasons)
    result.failure_states = dict(starts)
    write_result(out.parent / f"{out.name}.dagger.json", f"dagger.{cfg.mode}",
                 {**result.summary(), "config": _jsonable_config(cfg)})
    print(summary_line(f"dagger.{cfg.mode}", saved=result.episodes_saved, discarded=result.episodes_discarded,
                       frames=result.frames, expert_frames=result.expert_frames,
                       interventions=result.interventions, out=str(out)))
    return result


def _jsonable_config(cfg: DaggerCollectConfig) -> dict[str, Any]:
    d = asdict(cfg)
    d["cameras"] = list(cfg.cameras)
    d["image_size"] = list(cfg.image_size)
    return d
