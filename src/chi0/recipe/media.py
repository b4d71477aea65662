"""Rollout media for the report: one success and one failure per ablation-grid variant, as small GIFs.

Readers want to see what a failure looks like, not only how often it happens. A finished `chi0 demo`
run holds everything needed to show them: the `evaluate` step's models (checkpoint, buffer,
indicator, records file) and, beside each records file, the run's `SimTrialConfig`. A trial's
record depends on its seed alone, so a recorded trial can be re-run afterwards with a camera on,
instead of filming every trial of the run. `render_examples` picks the seeds from the records,
re-runs each one alone with rendering, and checks that the re-run ends as the record says (same
success, score, steps, milestones …): a GIF that disagrees with its record is flagged, never shown
as if it were that trial.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import shutil
from collections.abc import Iterator
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from chi0.eval.records import TrialRecord, read_records
from chi0.eval.sim import SimTrialConfig, run_sim_trials
from chi0.eval.video import VIDEO_FORMATS
from chi0.utils import get_logger, progress, read_json, summary_line, write_result
from chi0.utils.config import from_dict
from chi0.utils.gl import ensure_headless_gl

__all__ = ["EXAMPLE_KINDS", "grid_examples", "render_examples"]

log = get_logger(__name__)

EXAMPLE_KINDS = ("success", "failure")
CLIP_SIZE = (240, 320)  # H×W: large enough to see which cube slipped where (128×96 was not)
_IGNORED_EXTRA = ("video",)  # where the re-run's record may differ from the original: its film


def _run_folders(run_dir: Path) -> list[tuple[int | None, Path]]:
    """`(training seed, folder)` of every recipe run in `run_dir`: itself, or its `seed_<s>` folders."""
    if (run_dir / "steps.json").is_file():
        return [(None, run_dir)]
    found = sorted(((int(p.parent.name.removeprefix("seed_")), p.parent) for p in run_dir.glob("seed_*/steps.json")
                    if p.parent.name.removeprefix("seed_").lstrip("-").isdigit()), key=lambda x: x[0])
    if not found:
        raise FileNotFoundError(f"{run_dir / 'steps.json'}: not a chi0 demo run folder (no steps.json, no seed_*/)")
    return found


def _grid_models(folder: Path) -> dict[str, dict[str, Any]]:
    steps = read_json(folder / "steps.json")
    models = ((steps.get("evaluate") or {}).get("outputs") or {}).get("models")
    if not isinstance(models, dict):
        raise ValueError(f"{folder / 'steps.json'}: no finished 'evaluate' step; run chi0 demo to the end first")
    return {name: spec for name, spec in models.items() if name.startswith("grid/")}


def _trial_config(records: Path, run_folder: Path, first: TrialRecord) -> SimTrialConfig:
    """How the records' trials ran: the config their job result saved, else the recipe's settings."""
    result = records.with_name(records.stem + ".result.json")
    if result.is_file():  # every field a trial config was ever saved with is still one: unknown keys are refused
        saved = dict(read_json(result).get("config") or {})
        saved.setdefault("early_end", False)  # trials saved before early ends existed ran to their limit
        return from_dict(SimTrialConfig, saved, where=f"{result}: config")
    # a run whose sharded evaluation predates merged results: the evaluate step's own settings
    recipe = read_json(run_folder / "recipe_config.json")
    extra = first.extra or {}
    return SimTrialConfig(task=first.task, buffer=extra.get("buffer", "smoothing"), early_end=False,
                          latency=int(extra.get("latency", recipe.get("latency", 0))), variant=first.variant,
                          init=extra.get("init", "default"), max_steps=recipe.get("max_steps"),
                          request_every=recipe.get("request_every"),
                          perturbations={"slip_prob": recipe.get("slip_prob", 0.0),
                                         "action_noise": recipe.get("action_noise", 0.0)},
                          indicator=None if extra.get("indicator") in (None, "none") else extra["indicator"])


def _comparable(record: TrialRecord) -> dict[str, Any]:
    row = asdict(record)
    row["extra"] = {k: v for k, v in (row.get("extra") or {}).items() if k not in _IGNORED_EXTRA}
    return row


def grid_examples(run_dir: str | os.PathLike[str], per_variant: tuple[str, ...] = EXAMPLE_KINDS
                  ) -> list[dict[str, Any]]:
    """The trials to show: per grid variant and kind, the lowest-seed matching trial (first training seed first;
    a later training seed still being evaluated is skipped, so media can be made while the run goes on).

    A trial recorded as a failed run (its worker crashed twice) is never an example: there is no
    rollout to show. A variant without a trial of some kind gets an entry with `seed` None.
    """
    bad = [k for k in per_variant if k not in EXAMPLE_KINDS]
    if bad:
        raise ValueError(f"per_variant {bad}: expected kinds from {', '.join(EXAMPLE_KINDS)}")
    folders = _run_folders(Path(run_dir))
    grids = {}
    for training_seed, folder in folders:
        try:
            grids[training_seed] = _grid_models(folder)
        except ValueError:
            if not grids:  # the first training seed must be finished; later ones may still be running
                raise
            log.info("%s: evaluation not finished; its trials are not searched for examples", folder)
    folders = [(s, f) for s, f in folders if s in grids]
    examples: list[dict[str, Any]] = []
    for variant in grids[folders[0][0]]:
        for kind in per_variant:
            pick: dict[str, Any] = {"variant": variant, "kind": kind, "seed": None}
            for training_seed, folder in folders:
                spec = grids[training_seed][variant]
                records = [r for r in read_records(spec["records"]) if not (r.extra or {}).get("failed_run")]
                match = sorted((r for r in records if r.success == (kind == "success")), key=lambda r: r.seed)
                if match:
                    pick.update(seed=match[0].seed, training_seed=training_seed, record=match[0],
                                checkpoint=spec["checkpoint"], records=spec["records"],
                                config=_trial_config(Path(spec["records"]), folder, records[0]))
                    break
            examples.append(pick)
    return examples


def render_examples(run_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                    per_variant: tuple[str, ...] = EXAMPLE_KINDS, fmt: str = "gif",
                    size: tuple[int, int] = CLIP_SIZE, every: int = 4, threads: int = 1) -> dict[str, Any]:
    """Re-run one success and one failure per grid variant of the finished run `run_dir` with a camera on.

    Writes `<out_dir>/<variant>.<kind>.seed<seed>.<fmt>` per example (`size` = H×W frames, every
    `every`-th control tick, so the clip plays in real time) and `<out_dir>/media.json`; returns
    the same dict: per example the variant, kind, trial seed, training seed, path (None where the
    variant has no such trial) and `matches` (the re-run ended as its record; False is logged as
    a warning, since trials are meant to be deterministic per seed). `threads`: torch threads (small
    policies run fastest on one).
    """
    if fmt not in VIDEO_FORMATS:
        raise ValueError(f"fmt {fmt!r}: expected one of {', '.join(VIDEO_FORMATS)}")
    if every < 1 or min(size) < 1:
        raise ValueError(f"every={every}, size={size}: need every >= 1 and a frame of at least 1×1")
    examples = grid_examples(run_dir, per_variant)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ensure_headless_gl()
    torch.set_num_threads(threads)
    scratch = out / ".rerun"
    shutil.rmtree(scratch, ignore_errors=True)
    scratch.mkdir()
    rows: list[dict[str, Any]] = []
    try:
        with progress(total=sum(e["seed"] is not None for e in examples), desc="media", unit="trial") as bar:
            for ex in examples:
                row = {k: ex.get(k) for k in ("variant", "kind", "seed", "training_seed", "checkpoint")}
                row.update(path=None, matches=None)
                if ex["seed"] is not None:
                    row.update(_render_one(ex, out, scratch, fmt=fmt, size=size, every=every))
                    bar.update(1)
                rows.append(row)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    rendered = [r for r in rows if r["path"]]
    mismatched = [r for r in rendered if not r["matches"]]
    line = summary_line("demo media", run=str(run_dir), examples=len(rendered),
                        missing=len(rows) - len(rendered), mismatched=len(mismatched), out=str(out))
    payload = {"run": str(run_dir), "format": fmt, "size": list(size), "every": every, "examples": rows,
               "summary": line}
    write_result(out / "media.json", "recipe.media", payload)
    return payload


def _render_one(ex: dict[str, Any], out: Path, scratch: Path, *, fmt: str, size: tuple[int, int],
                every: int) -> dict[str, Any]:
    """Re-run one recorded trial alone with the camera on; move its clip into `out`; compare the record."""
    safe = "".join(c if c.isalnum() or c in "-_+" else "_" for c in ex["variant"])
    records = scratch / f"{safe}.{ex['kind']}.jsonl"
    config = dataclasses.replace(ex["config"], seed=ex["seed"], trials=1, batch=1, video=1, video_format=fmt,
                                 video_size=tuple(size), video_every=every)
    with _quiet():
        run_sim_trials(ex["checkpoint"], records, config)
    again = read_records(records)[0]
    target = out / f"{safe}.{ex['kind']}.seed{ex['seed']}.{fmt}"
    os.replace(again.extra["video"], target)
    matches = _comparable(again) == _comparable(ex["record"])
    if not matches:
        log.warning("%s seed %d: the re-run ended differently from its record (success %s vs %s, %s vs %s "
                    "steps); its clip is kept but flagged", ex["variant"], ex["seed"], again.success,
                    ex["record"].success, again.extra.get("steps"), ex["record"].extra.get("steps"))
    return {"path": str(target), "matches": matches, "success": again.success,
            "steps": again.extra.get("steps"), "bytes": target.stat().st_size}


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """One trial's own bar and note lines would drown the bar over examples: silence them (warnings still log)."""
    before = os.environ.get("CHI0_NO_PROGRESS")
    os.environ["CHI0_NO_PROGRESS"] = "1"
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        if before is None:
            os.environ.pop("CHI0_NO_PROGRESS", None)
        else:
            os.environ["CHI0_NO_PROGRESS"] = before
