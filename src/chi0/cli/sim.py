"""`chi0 sim`: collect expert demonstrations, replay datasets, list tasks."""

from __future__ import annotations

import argparse
import json
import os

from chi0.cli.args import add_backend_args, backend_args, image_size, positive_int
from chi0.cli.perturb import add_perturb, parse_perturb
from chi0.sim import FAILURE_STATES, MILESTONES, NUM_STAGES, TASKS, aloha_mirror_sign_map
from chi0.sim.collect import CollectConfig, collect
from chi0.sim.replay import replay_dataset
from chi0.sim.tasks import INITS
from chi0.utils import summary_line, write_result


def _collect(args: argparse.Namespace) -> int:
    cfg = CollectConfig(task=args.task, episodes=args.episodes, obs=args.obs, init=args.init, seed=args.seed,
                        failure_state=args.failure_state, perturbations=parse_perturb(args.perturb),
                        image_size=args.image_size, cameras=tuple(args.cameras.split(",")),
                        max_steps=args.max_steps, workers=args.workers, **backend_args(args),
                        only_success=args.only_success,
                        video_codec=args.video_codec, overwrite=args.overwrite,
                        extra_steps_after_success=args.extra_steps, operators=args.operators,
                        keep_failures=True if args.keep_failures else None, privileged=args.privileged)
    res = collect(args.out, cfg)
    for name, row in res.get("operators", {}).items():
        print(summary_line(f"operator {name}", **row))
    print(summary_line("sim collect", dataset=res["dataset"], episodes=res["episodes"],
                       written=res["episodes_written"], success_rate=res["success_rate"],
                       mean_score=res["mean_score"], seconds=res["seconds"]))
    return 0


def _replay(args: argparse.Namespace) -> int:
    eps = [int(e) for e in args.episodes.split(",")] if args.episodes else None
    res = replay_dataset(args.dataset, task=args.task, episodes=eps)
    if args.json_out:
        write_result(args.json_out, "sim.replay", res)
    print(summary_line("sim replay", dataset=res["dataset"], replayed=res["replayed"],
                       succeeded=res["succeeded"], success_rate=res["success_rate"],
                       failed=",".join(map(str, res["failed_episodes"])) or "none"))
    return 0


def _info(args: argparse.Namespace) -> int:
    facts = {t: {"num_stages": NUM_STAGES[t], "milestones": MILESTONES[t], "failure_states": FAILURE_STATES[t]}
             for t in TASKS}
    facts["mirror_sign_map"] = aloha_mirror_sign_map().tolist()  # type: ignore[assignment]
    print(json.dumps(facts, indent=2))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("sim", help="simulated ALOHA benchmark: collect expert data, replay datasets")
    g = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")

    c = g.add_parser("collect", help="expert demonstrations -> LeRobot v3.0 dataset")
    c.add_argument("--task", default="transfer_cube", choices=TASKS)
    c.add_argument("--episodes", type=positive_int, default=10)
    c.add_argument("--obs", default="state", choices=("state", "pixels"))
    c.add_argument("--out", required=True, help="dataset folder to create")
    c.add_argument("--init", default="default", choices=INITS, help="initial-state distribution")
    c.add_argument("--seed", type=int, default=0, help="episode i uses seed SEED+i")
    c.add_argument("--failure-state", default=None, help="start every episode in this failure state ('all' cycles)")
    add_perturb(c)
    c.add_argument("--image-size", type=image_size, default=(96, 128), help="HxW for pixel observations")
    c.add_argument("--cameras", default="top", help="comma-separated cameras (top,left_wrist,right_wrist)")
    c.add_argument("--max-steps", type=positive_int, default=None, help="episode time limit (control steps at 50 Hz)")
    c.add_argument("--workers", type=positive_int, default=max(1, min(4, (os.cpu_count() or 1))),
                   help="processes simulating episodes in parallel")
    add_backend_args(c, "episodes")
    c.add_argument("--extra-steps", type=int, default=10,
                   help="frames recorded after success (the expert keeps acting: release, retreat)")
    c.add_argument("--only-success", action="store_true", help="write only successful episodes")
    c.add_argument("--operators", default=None,
                   help="operator mixture instead of the flawless expert, e.g. better:0.3,okay:0.4,worse:0.3 "
                        "(failed episodes are then dropped unless --keep-failures)")
    c.add_argument("--keep-failures", action="store_true", help="write failed episodes too")
    c.add_argument("--privileged", action="store_true",
                   help="--obs pixels: also record observation.environment_state (simulator object poses); "
                        "off by default, so pixel policies see only cameras, joints and the prompt")
    c.add_argument("--video-codec", default="av1", choices=("av1", "h264"))
    c.add_argument("--overwrite", action="store_true")
    c.set_defaults(handler=_collect)

    r = g.add_parser("replay", help="open-loop replay of a dataset's episodes from their recorded initial state")
    r.add_argument("dataset")
    r.add_argument("--task", default=None, choices=TASKS, help="override the recorded sim task")
    r.add_argument("--episodes", default=None, help="comma-separated episode indices (default: all)")
    r.add_argument("--json-out", default=None, help="write the per-episode result JSON here")
    r.set_defaults(handler=_replay)

    i = g.add_parser("info", help="tasks, stages, milestones, failure states, mirror sign map (JSON)")
    i.set_defaults(handler=_info)
    p.set_defaults(handler=lambda a: (p.print_help(), 0)[1])
