"""`chi0 deploy`: drive a robot with a policy (checkpoint or ws:// server) through an action buffer."""

from __future__ import annotations

import argparse
import json
import signal

from chi0.cli.args import int_at_least, non_negative_float, positive_float, positive_int
from chi0.deploy.jobs import DeployConfig, load_any_policy, run_deploy
from chi0.eval.evidence import compare_buffers, format_table


def _params(items: list[str]) -> dict:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"--buffer-param: expected KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _sigterm(signum: int, frame: object) -> None:
    from chi0.deploy.robots.guards import Terminated

    raise Terminated("SIGTERM")


def _dry_run(args: argparse.Namespace) -> int:
    """Connect to the Piper arms without enabling them; print status, faults and limits as JSON."""
    from chi0.deploy.robots.cameras import parse_camera_spec
    from chi0.deploy.robots.piper import parse_piper_spec, piper_dry_run

    kind, _, body = args.robot.partition(":")
    if kind != "piper":
        raise ValueError(f"--dry-run: needs --robot piper:..., got {args.robot!r}")
    cfg = parse_piper_spec(body, cameras=parse_camera_spec(args.camera) or None)
    print(json.dumps(piper_dry_run(cfg), indent=2, default=str))
    return 0


def _run(args: argparse.Namespace) -> int:
    # SIGINT and SIGTERM always mean "stop the arms (park, damp, disable), exit": a deploy started in
    # the background by a script inherits SIGINT ignored, and `kill -INT` would then leave the robot
    # running; SIGTERM (systemd, `kill`) would end the process with the arms enabled
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _sigterm)
    if args.dry_run:
        return _dry_run(args)
    if not args.policy:
        raise ValueError("--policy: required (a chi0 checkpoint folder or ws://HOST:PORT)")
    if args.compare:
        kind, _, task = args.robot.partition(":")
        if kind != "sim" or not task:
            raise ValueError(f"--robot: --compare needs sim:<task>, got {args.robot!r}")
        policy = load_any_policy(args.policy, api_key=args.api_key, obs_format=args.obs_format, seed=args.seed,
                                 wait_s=args.wait_for_server)
        result = compare_buffers(
            policy, task=task, buffers=[b for b in args.buffers.split(",") if b],
            delays=[int(d) for d in args.delays.split(",") if d], episodes=args.episodes, seed=args.seed,
            max_steps=args.steps, out=args.out)
        print(format_table(result))
        return 0

    result = run_deploy(DeployConfig(
        policy=args.policy, robot=args.robot, buffer=args.buffer, buffer_params=_params(args.buffer_param),
        latency=args.latency, rate=args.rate, steps=args.steps, episodes=args.episodes, seed=args.seed,
        max_delta=args.max_delta, api_key=args.api_key, obs_format=args.obs_format, indicator=args.indicator,
        cfg_scale=args.cfg_scale,
        inference_rate=args.inference_rate, realtime_priority=args.realtime_priority, out=args.out,
        inference=args.inference, on_inference_death=args.on_inference_death, cameras=args.camera,
        prompt=args.prompt, wait_for_server=args.wait_for_server))
    return 3 if result.get("stopped") else 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("deploy", help="run a policy on a robot through an action buffer (sim or wall clock)")
    p.add_argument("--policy", default=None, help="chi0 checkpoint folder or ws://HOST:PORT (required but for --dry-run)")
    p.add_argument("--robot", default="sim:transfer_cube",
                   help="sim:<task> | kinematic:<dim> | piper:left=CAN_L,right=CAN_R[,speed=30][,interface=socketcan]")
    p.add_argument("--camera", default=None, metavar="NAME=DEVICE,...",
                   help="real robots: cameras, e.g. top=/dev/video0,wrist=/dev/video2 (fake = synthetic frames)")
    p.add_argument("--prompt", default=None, help="real robots: the task string the policy was trained with")
    p.add_argument("--inference", choices=("process", "thread"), default="process",
                   help="wall clock, checkpoint folder: infer in a child process (default) or a thread")
    p.add_argument("--on-inference-death", choices=("restart", "exit"), default="restart",
                   help="when the inference process dies: the robot holds, then restart it or stop the run")
    p.add_argument("--buffer", default="smoothing",
                   help="sync | naive_async | temporal_ensembling | aggregate[:fn] | smoothing | rtc | smoothing+rtc "
                        "(default: %(default)s)")
    p.add_argument("--buffer-param", action="append", default=[], metavar="KEY=VALUE",
                   help="buffer parameter, e.g. d_max=8 (repeatable)")
    p.add_argument("--latency", type=int_at_least(0), default=None,
                   help="simulated time with this injected delay in control ticks (default: wall-clock time)")
    p.add_argument("--rate", type=positive_float, default=None, help="control rate in Hz (wall clock; default robot's)")
    p.add_argument("--inference-rate", type=positive_float, default=None, help="request rate in Hz (default back-to-back)")
    p.add_argument("--realtime-priority", type=int, default=None, metavar="N",
                   help="wall clock: run the control thread SCHED_FIFO at priority N (Linux, CAP_SYS_NICE)")
    p.add_argument("--steps", type=positive_int, default=None,
                   help="control ticks per episode (default: the sim task's episode limit, else 400)")
    p.add_argument("--episodes", type=positive_int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-delta", type=positive_float, default=0.2, help="safety: max joint change per tick (> 0)")
    p.add_argument("--wait-for-server", type=non_negative_float, default=10.0, metavar="SECONDS",
                   help="ws:// policy: wait this long for a server that is not answering yet (default 10)")
    p.add_argument("--api-key", default=None, help="API key for a ws:// server (or CHI0_API_KEY)")
    p.add_argument("--obs-format", choices=("lerobot", "openpi"), default="lerobot",
                   help="observation keys sent to a ws:// server")
    p.add_argument("--indicator", choices=("positive", "negative", "none"), default=None,
                   help="advantage indicator (default: positive for an advantage-conditioned checkpoint, else none)")
    p.add_argument("--cfg-scale", type=float, default=None, metavar="W",
                   help="classifier-free guidance weight for an advantage-conditioned checkpoint (default: none)")
    p.add_argument("--out", default=None, help="folder for deploy_result.json (default: runs/deploy/<time>)")
    p.add_argument("--dry-run", action="store_true",
                   help="piper: connect, print each arm's status, faults and limits, enable nothing")
    p.add_argument("--compare", action="store_true",
                   help="run every --buffers × --delays in simulated time instead (evidence table)")
    p.add_argument("--buffers", default="sync,naive_async,temporal_ensembling,aggregate,smoothing,rtc,smoothing+rtc")
    p.add_argument("--delays", default="0,4,8,12")
    p.set_defaults(handler=_run)
