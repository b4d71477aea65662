"""`chi0 data`: inspect LeRobot datasets and split / select / merge / replay their episodes."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from chi0.cli.augment import add_commands, add_format_arg
from chi0.data import merge_datasets, open_dataset, select_episodes, split_dataset
from chi0.data.view import view_episode
from chi0.utils import summary_line, write_result


def _episode_list(text: str) -> list[int]:
    """`0,2,5-7` -> [0, 2, 5, 6, 7]."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = part.split("-", 1)
                out.extend(range(int(a), int(b) + 1))
            else:
                out.append(int(part))
        except ValueError:
            raise argparse.ArgumentTypeError(f"episode list {text!r}: expected e.g. 0,2,5-7") from None
    return out


def dataset_summary(root: str | Path) -> dict[str, Any]:
    ds = open_dataset(root)
    lengths = ds.episode_lengths
    return {
        "root": str(ds.root), "version": ds.version, "fps": ds.fps, "robot_type": ds.robot_type,
        "episodes": ds.num_episodes, "frames": ds.num_frames,
        "episode_length": {"min": min(lengths), "max": max(lengths), "mean": sum(lengths) / len(lengths)}
        if lengths else None,
        "tasks": ds.tasks, "cameras": ds.camera_keys, "video_keys": ds.video_keys,
        "features": {k: {"dtype": v["dtype"], "shape": v["shape"], "names": v.get("names")}
                     for k, v in ds.features.items()},
        "codec": {k: ds.features[k].get("info", {}).get("video.codec") for k in ds.video_keys},
    }


def _info(args: argparse.Namespace) -> int:
    facts = dataset_summary(args.path)
    if args.json:
        print(json.dumps(facts, indent=2))
        return 0
    print(f"{facts['root']}: LeRobot {facts['version']}, {facts['fps']} fps, robot {facts['robot_type']}")
    el = facts["episode_length"]
    print(f"  episodes {facts['episodes']}, frames {facts['frames']}"
          + (f" (length min {el['min']}, mean {el['mean']:.1f}, max {el['max']})" if el else ""))
    print(f"  tasks ({len(facts['tasks'])}):")
    for i, t in enumerate(facts["tasks"]):
        print(f"    {i}: {t}")
    print(f"  cameras: {', '.join(facts['cameras']) or 'none'}")
    print("  features:")
    for k, v in facts["features"].items():
        codec = f" [{facts['codec'][k]}]" if k in facts["codec"] else ""
        print(f"    {k:36s} {v['dtype']:8s} {v['shape']}{codec}")
    return 0


def _finish(job: str, out: Path, result: dict[str, Any], t0: float) -> int:
    result["seconds"] = round(time.perf_counter() - t0, 3)
    write_result(out.parent / f"{out.name}.result.json", job, result)
    print(summary_line(job, **{k: v for k, v in result.items() if not isinstance(v, list | dict)}))
    return 0


def _split(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    rec = split_dataset(args.path, args.subsets, args.seed, args.out, val_episodes=args.val_episodes,
                        overwrite=args.overwrite, format=args.format)
    sizes = [len(s) for s in rec["subsets"]]
    return _finish("data split", Path(args.out), {"out": str(args.out), "subsets": rec["subsets"], "val": rec["val"],
                                                  "n_subsets": len(sizes), "episodes_per_subset": str(sizes),
                                                  "val_episodes": len(rec["val"])}, t0)


def _select(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    out = select_episodes(args.path, args.episodes, args.out, task=args.task, overwrite=args.overwrite,
                          format=args.format)
    ds = open_dataset(out)
    return _finish("data select", Path(out), {"out": str(out), "format": ds.version, "episodes": ds.num_episodes,
                                              "frames": ds.num_frames}, t0)


def _merge(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    out = merge_datasets(args.paths, args.out, overwrite=args.overwrite, format=args.format)
    ds = open_dataset(out)
    return _finish("data merge", Path(out), {"out": str(out), "format": ds.version, "inputs": len(args.paths),
                                             "episodes": ds.num_episodes, "frames": ds.num_frames}, t0)


def _replay(args: argparse.Namespace) -> int:
    try:
        from chi0.sim.replay import replay_dataset  # optional [sim] extra: the error below says so
    except ImportError as exc:
        print(f"chi0: error: `chi0 data replay` needs the simulator (chi0.sim.replay): {exc}", file=sys.stderr)
        return 1

    res = replay_dataset(args.dataset, task=args.task, episodes=args.episodes)
    if args.json_out:
        write_result(args.json_out, "data.replay", res)
    print(summary_line("data replay", dataset=res.get("dataset", args.dataset), replayed=res.get("replayed"),
                       succeeded=res.get("succeeded"), success_rate=res.get("success_rate"),
                       failed=",".join(map(str, res.get("failed_episodes", []))) or "none"))
    return 0


def _view(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    res = view_episode(args.path, args.episode, out=args.out, serve=args.serve, web_port=args.web_port)
    if args.serve:
        print(f"data view: serving episode {args.episode} of {args.path} at {res['serving']} "
              f"(web viewer on port {args.web_port or 9090}); Ctrl-C to stop", flush=True)
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            return 0
    return _finish("data view", Path(res["out"]), {**res, "cameras": len(res["cameras"]),
                                                   "curves": ",".join(res["curves"]),
                                                   "labels": ",".join(res["labels"]) or "none"}, t0)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="inspect, split, select, merge and replay LeRobot datasets")
    dsub = p.add_subparsers(dest="data_command", metavar="SUBCOMMAND")
    p.set_defaults(handler=lambda a: p.print_help() or 2)

    i = dsub.add_parser("info", help="version, fps, features, episodes, frames, tasks, cameras")
    i.add_argument("path", help="LeRobot dataset folder (v3.0 or v2.1)")
    i.add_argument("--json", action="store_true", help="print JSON instead of text")
    i.set_defaults(handler=_info)

    s = dsub.add_parser("split", help="random disjoint partition by episode into N subsets (Model Arithmetic)")
    s.add_argument("path", help="source dataset")
    s.add_argument("--subsets", type=int, required=True, help="number of subsets N")
    s.add_argument("--seed", type=int, default=42, help="random seed (default 42, as the reference)")
    s.add_argument("--val-episodes", type=int, default=0, help="episodes held out as out/val (default 0)")
    s.add_argument("--out", required=True, help="output folder (gets subset_<i>/, val/, split.json)")
    s.add_argument("--overwrite", action="store_true")
    add_format_arg(s)
    s.set_defaults(handler=_split)

    e = dsub.add_parser("select", help="copy chosen episodes (by index or task) into a new dataset")
    e.add_argument("path", help="source dataset")
    group = e.add_mutually_exclusive_group(required=True)
    group.add_argument("--episodes", type=_episode_list, help="episode indices, e.g. 0,2,5-9 (order kept)")
    group.add_argument("--task", help="every episode whose tasks include this string")
    e.add_argument("--out", required=True, help="output dataset folder")
    e.add_argument("--overwrite", action="store_true")
    add_format_arg(e)
    e.set_defaults(handler=_select)

    m = dsub.add_parser("merge", help="concatenate datasets with equal fps and features into one")
    m.add_argument("paths", nargs="+", help="input datasets, in order")
    m.add_argument("--out", required=True, help="output dataset folder")
    m.add_argument("--overwrite", action="store_true")
    add_format_arg(m)
    m.set_defaults(handler=_merge)

    r = dsub.add_parser("replay", help="replay a dataset's actions in the simulator from its initial states")
    r.add_argument("dataset", help="dataset recorded by `chi0 sim collect`")
    r.add_argument("--task", default=None, help="sim task to replay in (default: the recorded sim_task)")
    r.add_argument("--episodes", type=_episode_list, default=None, help="episode indices, e.g. 0-4")
    r.add_argument("--json-out", default=None, help="write the result JSON here")
    r.set_defaults(handler=_replay)

    v = dsub.add_parser("view", help="one episode in the Rerun viewer: cameras, state/action curves, χ0 labels",
                        description="Log an episode's camera streams, state and action curves and (where present) "
                                    "stage, progress, advantage indicator and intervention columns with rerun-sdk "
                                    "(pip install 'chi0[view]'). Writes an .rrd file (open with `rerun FILE`), "
                                    "or serves the web viewer with --serve.")
    v.add_argument("path", help="LeRobot dataset folder (v3.0 or v2.1)")
    v.add_argument("--episode", type=int, default=0, help="episode index (default 0)")
    v.add_argument("--out", default=None, help="recording file (default: <dataset>_episode_<N>.rrd beside it)")
    v.add_argument("--serve", action="store_true", help="serve the web viewer instead of writing a file")
    v.add_argument("--web-port", type=int, default=None, help="web viewer port with --serve (default 9090)")
    v.set_defaults(handler=_view)

    add_commands(dsub)  # mirror, time-scale
