"""Evidence on the simulated benchmark: what DAgger data and augmentation buy under slip perturbations.

Arms (each a policy trained on one dataset, evaluated under the same perturbations):

* `demos` — demonstrations only;
* `heuristic` — demonstrations + heuristic DAgger (expert recoveries from failure states);
* `standard` — demonstrations + standard DAgger collected with the `demos` policy, with the same
  number of added frames as `heuristic` (as close as whole episodes allow; both counts reported);
* `mirror` — demonstrations + their mirror images (also evaluated on the mirrored task);
* `time_scale` — demonstrations + sped-up copies.

This pillar neither trains nor evaluates by itself: the caller (the recipe, or `chi0 dagger
evidence`) passes `train_fn`, `eval_fn`, `load_policy` and the deploy `runner`, so the dagger pillar
imports no other pillar.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import chi0.data as data
from chi0.dagger.collect import DaggerCollectConfig, PolicyRunner, collect
from chi0.dagger.detect import DetectorConfig
from chi0.data.augment import MirrorConfig, TimeScaleConfig, mirror_dataset, time_scale_dataset
from chi0.keys import ENV_KEY, camera_name
from chi0.utils import atomic_write_text, get_logger, summary_line, write_result
from chi0.utils.figures import metric_bars
from chi0.utils.stats import trial_table

log = get_logger(__name__)

TrainFn = Callable[[Path, Path], Path]
"""`train_fn(dataset_root, out_dir) -> checkpoint folder`."""
EvalFn = Callable[[Path, str, Mapping[str, Any] | None, Path], Mapping[str, Any]]
"""`eval_fn(checkpoint, task, perturbations, out_dir) -> figures` (success_rate, throughput, retry_cost,
score, … as the eval tool reports them)."""
LoadFn = Callable[[Path], Any]

ARMS = ("demos", "heuristic", "standard", "mirror", "time_scale")


@dataclass(frozen=True)
class EvidenceConfig:
    task: str = "transfer_cube"
    arms: tuple[str, ...] = ARMS
    slip_prob: float = 0.02
    """Slip perturbation used for evaluation and for DAgger collection (chi0.sim perturbations)."""
    heuristic_episodes: int = 10
    max_standard_episodes: int = 40
    mirror_ratio: float = 1.0
    time_scale_factor: int = 2
    time_scale_ratio: float = 0.5
    seed: int = 1000
    """DAgger seeds start here (demonstrations usually use seeds from 0)."""
    detector: DetectorConfig = field(default_factory=DetectorConfig)
    max_policy_steps: int | None = None
    max_expert_steps: int | None = None

    def __post_init__(self) -> None:  # an EvidenceConfig that exists is a valid one (chi0.utils.config)
        unknown = [a for a in self.arms if a not in ARMS]
        if unknown:
            raise ValueError(f"evidence arms {unknown} unknown; expected some of {ARMS}")

    @property
    def perturbations(self) -> dict[str, Any] | None:
        return {"slip_prob": self.slip_prob} if self.slip_prob > 0 else None


def _data():
    return data


def collect_config_for(demos: Any, cfg: EvidenceConfig, mode: str, episodes: int, seed: int) -> DaggerCollectConfig:
    """A DAgger collection that records exactly the observations the demonstrations hold."""
    cams = [camera_name(k) for k in demos.camera_keys]
    kwargs: dict[str, Any] = {"obs": "pixels" if cams else "state"}
    if cams:
        spec = demos.features[demos.camera_keys[0]]
        kwargs.update(cameras=tuple(cams), image_size=(int(spec["shape"][0]), int(spec["shape"][1])),
                      image_dtype=spec["dtype"],
                      video_codec=str((spec.get("info") or {}).get("video.codec", "h264")))
    return DaggerCollectConfig(task=cfg.task, mode=mode, episodes=episodes, seed=seed, perturbations=cfg.perturbations,
                         detector=cfg.detector, max_policy_steps=cfg.max_policy_steps,
                         max_expert_steps=cfg.max_expert_steps,
                         label_stages="stage_index" in demos.features, **kwargs)


def _prefix_matching(ds: Any, target: int) -> list[int]:
    """The prefix of episodes whose total length is closest to `target` frames."""
    cum = np.cumsum(ds.episode_lengths)
    k = int(np.argmin(np.abs(cum - target))) + 1
    return list(range(k))


def _mean(figure: Any) -> Any:
    """A `{"mean": …, "se": …}` figure as its rounded mean (other values as they are)."""
    return round(float(figure["mean"]), 1) if isinstance(figure, Mapping) and figure.get("mean") is not None else figure


def _describe(perturbations: Mapping[str, Any] | None) -> str:
    return ", ".join(f"{k}={v}" for k, v in perturbations.items()) if perturbations else "none"


def write_evidence_report(result: Mapping[str, Any], work: Path) -> Path:
    """`dagger_evidence.md` (one table per evaluated task) and `dagger_evidence.png` (bars, task)."""
    task = result["task"]
    arms = result["arms"]
    lines = ["# DAgger and augmentation evidence", "",
             f"Task `{task}`, perturbations: {_describe(result.get('perturbations'))}; "
             f"{result.get('demo_episodes')} demonstration episodes ({result.get('demo_frames')} frames)."]
    if "heuristic_added_frames" in result:
        lines.append(f"Heuristic DAgger added {result['heuristic_added_frames']} frames; standard DAgger "
                     f"{result.get('standard_added_frames', '—')} frames in {result.get('standard_episodes', '—')} "
                     f"episodes ({result.get('standard_expert_frames', '—')} of them expert corrections).")
    tasks = [task, *sorted({t for row in arms.values() for t in row if t.endswith("_mirrored") and t != task})]
    for t in tasks:
        rows = {arm: row[t] for arm, row in arms.items() if t in row}
        lines += ["", f"## Evaluated on `{t}`", ""]
        lines += trial_table(rows, ("arm", "training frames"), {a: [str(arms[a]["frames"])] for a in rows})
    lines += ["", "Mean ± standard error over trials (chi0.eval).", "", "![evidence](dagger_evidence.png)", ""]
    metric_bars({arm: row[task] for arm, row in arms.items()}, work / "dagger_evidence.png",
                title=f"{task} under {_describe(result.get('perturbations'))} (mean ± SE over trials)")
    path = work / "dagger_evidence.md"
    atomic_write_text(path, "\n".join(lines))
    return path


def run_dagger_evidence(demos_root: str | os.PathLike[str], work_dir: str | os.PathLike[str], *,
                        train_fn: TrainFn, eval_fn: EvalFn, load_policy: LoadFn, runner: PolicyRunner,
                        config: EvidenceConfig | None = None) -> dict[str, Any]:
    """Build every arm's dataset, train one policy per arm, evaluate all under slip; return a table."""
    cfg = config or EvidenceConfig()  # validated when built
    data = _data()

    demos_root, work = Path(demos_root), Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    demos = data.open_dataset(demos_root)
    datasets: dict[str, Path] = {"demos": demos_root}
    facts: dict[str, Any] = {"demo_episodes": demos.num_episodes, "demo_frames": demos.num_frames}
    ckpts: dict[str, Path] = {}

    def trained(arm: str) -> Path:
        if arm not in ckpts:
            ckpts[arm] = Path(train_fn(datasets[arm], work / f"ckpt_{arm}"))
        return ckpts[arm]

    need_dagger = {"heuristic", "standard"} & set(cfg.arms)
    if need_dagger:
        demos_i = _data().with_constant_columns(demos_root, work / "demos_intervention", {"intervention": 1})
        h_root = work / "dagger_heuristic"
        if not (h_root / "meta" / "info.json").is_file():
            collect(h_root, collect_config_for(demos, cfg, "heuristic", cfg.heuristic_episodes, cfg.seed))
        heur = data.open_dataset(h_root)
        added = heur.num_frames
        facts["heuristic_added_frames"] = added
        if "heuristic" in cfg.arms:
            datasets["heuristic"] = data.merge_datasets([demos_i, h_root], work / "train_heuristic", overwrite=True)
        if "standard" in cfg.arms:
            s_root = work / "dagger_standard"
            policy = load_policy(trained("demos"))
            i = 0
            while i < cfg.max_standard_episodes:
                have = data.open_dataset(s_root).num_frames if (s_root / "meta" / "info.json").is_file() else 0
                if have >= added:
                    break
                collect(s_root, collect_config_for(demos, cfg, "standard", 1, cfg.seed + 10_000 + i),
                        policy=policy, runner=runner)
                i += 1
            if not (s_root / "meta" / "info.json").is_file():
                raise RuntimeError(f"{s_root}: standard DAgger saved no episode in {i} tries (every correction "
                                   f"failed); raise max_standard_episodes or check the expert")
            std = data.open_dataset(s_root)
            keep = _prefix_matching(std, added)
            s_sel = data.select_episodes(s_root, keep, work / "dagger_standard_matched", overwrite=True)
            matched = data.open_dataset(s_sel)
            facts.update(standard_added_frames=matched.num_frames, standard_episodes=matched.num_episodes,
                         standard_expert_frames=int(sum((matched.episode(e)["intervention"] == 1).sum()
                                                        for e in range(matched.num_episodes))))
            datasets["standard"] = data.merge_datasets([demos_i, s_sel], work / "train_standard", overwrite=True)
    if "mirror" in cfg.arms:
        env_mirror = None
        if ENV_KEY in demos.features:  # the task's own layout (rigid poses, or the towel's cloth descriptor)
            from chi0.sim.mirror import environment_state_mirror  # optional [sim] extra, as in dagger.collect
            env_mirror = environment_state_mirror(cfg.task)
        datasets["mirror"] = mirror_dataset(
            demos_root, work / "train_mirror", overwrite=True,
            config=MirrorConfig(robot="aloha", ratio=cfg.mirror_ratio, merge=True,
                                environment_state="custom" if env_mirror else "keep",
                                environment_state_mirror=env_mirror)).out
    if "time_scale" in cfg.arms:
        datasets["time_scale"] = time_scale_dataset(
            demos_root, work / "train_time_scale", overwrite=True,
            config=TimeScaleConfig(factor=cfg.time_scale_factor, ratio=cfg.time_scale_ratio, merge=True)).out

    table: dict[str, dict[str, Any]] = {}
    from chi0.sim.tasks import mirrored_task  # optional [sim] extra, as in dagger.collect

    mirrored = mirrored_task(cfg.task)
    for arm in cfg.arms:
        ckpt = trained(arm)
        row: dict[str, Any] = {"dataset": str(datasets[arm]),
                               "frames": data.open_dataset(datasets[arm]).num_frames,
                               "checkpoint": str(ckpt)}
        row[cfg.task] = dict(eval_fn(ckpt, cfg.task, cfg.perturbations, work / f"eval_{arm}"))
        if arm in ("demos", "mirror") and "mirror" in cfg.arms:
            row[mirrored] = dict(eval_fn(ckpt, mirrored, cfg.perturbations, work / f"eval_{arm}_mirrored"))
        table[arm] = row
        log.info("evidence %s: %s", arm, row[cfg.task])
    result = {"task": cfg.task, "perturbations": cfg.perturbations, **facts, "arms": table,
              "config": asdict(cfg)}
    write_result(work / "dagger_evidence.json", "dagger.evidence", result)
    write_evidence_report(result, work)
    print(summary_line("dagger.evidence", task=cfg.task, arms=",".join(cfg.arms),
                       **{f"{a}_sr": _mean(table[a][cfg.task].get("success_rate")) for a in cfg.arms}))
    return result
