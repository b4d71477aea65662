"""`chi0 data mirror|time-scale`: spatio-temporal augmentation of a LeRobot dataset.

`chi0.cli.data` adds these commands to its group (`add_commands`).
"""

from __future__ import annotations

import argparse
import json

from chi0.data.augment import MirrorConfig, TimeScaleConfig, mirror_dataset, time_scale_dataset
from chi0.data.format import WRITABLE_VERSIONS


def add_format_arg(p: argparse.ArgumentParser) -> None:
    """`--format v2.1|v3.0` on every command that writes a dataset from a dataset (default: the input's)."""
    p.add_argument("--format", choices=WRITABLE_VERSIONS, default=None,
                   help="LeRobot version of the output (default: the input's own; v2.1 is what openpi reads)")


def _camera_map(text: str | None) -> dict[str, str] | None:
    if not text:
        return None
    if text.lstrip().startswith("{"):
        try:
            value = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--camera-map: not valid JSON ({exc})") from None
        if not isinstance(value, dict):
            raise ValueError("--camera-map: expected a JSON object {camera: camera}")
        return {str(k): str(v) for k, v in value.items()}
    out = {}
    for pair in text.split(","):
        a, sep, b = pair.partition("=")
        if not sep:
            raise ValueError(f"--camera-map: expected A=B[,C=D], got {pair!r}")
        out[a.strip()] = b.strip()
    return out


def _sim_info_mirror():
    """The simulator's episode-metadata mirror (initial state, task) when the simulator is installed: the
    mirrored episodes of `chi0 sim collect` data then replay with `chi0 data replay`."""
    try:
        from chi0.sim.mirror import mirror_sim_info  # optional [sim] extra: plain mirroring without it
    except ImportError:
        return None
    return mirror_sim_info


def _sim_env_mirror(dataset: str):
    """`--env-state sim`: the environment_state mirror of the simulator task that recorded `dataset`
    (its episodes' `sim_task`), e.g. the towel's cloth descriptor, which 'poses' cannot mirror."""
    from chi0.data import open_dataset
    try:
        from chi0.sim.mirror import environment_state_mirror  # optional [sim] extra
        from chi0.sim.tasks import get_family
    except ImportError as exc:
        raise SystemExit(f"--env-state sim needs the simulator (pip install 'chi0[sim]'): {exc}") from exc
    ds = open_dataset(dataset)
    tasks = {str(ds.episode_info(e).get("sim_task") or "") for e in range(ds.num_episodes)}
    if "" in tasks or len({get_family(t).name for t in tasks}) != 1:
        raise ValueError(f"{dataset}: --env-state sim needs every episode to name one simulator task "
                         f"(episode info 'sim_task', written by chi0 sim collect); found {sorted(tasks)}")
    return environment_state_mirror(sorted(tasks)[0])


def _mirror(args: argparse.Namespace) -> int:
    signs = [float(v) for v in args.signs.split(",")] if args.signs else None
    sim_mode = args.env_state == "sim"
    cfg = MirrorConfig(robot=args.robot, signs=signs, camera_map=_camera_map(args.camera_map), ratio=args.ratio,
                       merge=args.merge, seed=args.seed, environment_state="custom" if sim_mode else args.env_state,
                       environment_state_mirror=_sim_env_mirror(args.dataset) if sim_mode else None,
                       swap_task_words=not args.keep_task, episode_info=_sim_info_mirror())
    mirror_dataset(args.dataset, args.out, config=cfg, overwrite=args.overwrite, format=args.format)
    return 0


def _time_scale(args: argparse.Namespace) -> int:
    cfg = TimeScaleConfig(factor=args.factor, ratio=args.ratio, merge=args.merge, seed=args.seed)
    time_scale_dataset(args.dataset, args.out, config=cfg, overwrite=args.overwrite, format=args.format)
    return 0


def add_commands(asub: argparse._SubParsersAction) -> None:
    """Add `mirror` and `time-scale` to any subparser group (so `chi0 data` can offer them too)."""
    m = asub.add_parser("mirror", help="flip images, swap left/right cameras and arms, apply the joint sign map")
    m.add_argument("dataset", help="source LeRobot dataset (v3.0 or v2.1)")
    m.add_argument("--out", required=True, help="output dataset folder")
    m.add_argument("--robot", default="aloha",
                   help="sign-map preset (aloha, piper, arx, swap-only) or a JSON file {\"signs\": [...], "
                        "\"cameras\": {...}}")
    m.add_argument("--signs", default=None, help="explicit comma-separated ±1 per joint (7 or 14 values)")
    m.add_argument("--camera-map", default=None,
                   help="camera pairs A=B[,C=D] or JSON; default pairs *left*/*right* names, centred cameras stay")
    m.add_argument("--env-state", choices=("keep", "poses", "drop", "sim"), default="keep",
                   help="observation.environment_state: copy, mirror as object poses (x,y,z,quat) through "
                        "x = 0, drop, or mirror as the recording simulator task's layout says (sim: rigid "
                        "poses or the towel's cloth descriptor)")
    m.add_argument("--keep-task", action="store_true",
                   help="keep task strings as they are (default: swap the words left/right in them)")
    m.add_argument("--ratio", type=float, default=1.0, help="fraction of episodes to mirror")
    m.add_argument("--merge", action="store_true", help="write the originals too (mirrored copies after them)")
    m.add_argument("--seed", type=int, default=0)
    m.add_argument("--overwrite", action="store_true")
    add_format_arg(m)
    m.set_defaults(handler=_mirror)
    t = asub.add_parser("time-scale", help="keep every N-th frame of a fraction of episodes (speed variation)")
    t.add_argument("dataset", help="source LeRobot dataset (v3.0 or v2.1)")
    t.add_argument("--out", required=True, help="output dataset folder")
    t.add_argument("--factor", type=int, default=2, help="keep every N-th frame (N >= 2)")
    t.add_argument("--ratio", type=float, default=0.5, help="fraction of episodes to speed up")
    t.add_argument("--merge", action="store_true", help="write the originals too (sped-up copies after them)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--overwrite", action="store_true")
    add_format_arg(t)
    t.set_defaults(handler=_time_scale)
