"""`chi0 dagger collect`: heuristic or standard DAgger episodes (simulated benchmark, or a real robot with a human)."""

from __future__ import annotations

import argparse

from chi0.cli.perturb import add_perturb, parse_perturb
from chi0.dagger import DaggerCollectConfig, DetectorConfig, collect
from chi0.dagger.events import DEFAULT_KEYMAP, Event, KeyboardEvents
from chi0.dagger.evidence import EvidenceConfig
from chi0.dagger.human import HumanDaggerConfig, collect_human
from chi0.deploy.jobs import load_any_policy, load_wallclock_policy
from chi0.deploy.robots.cameras import parse_camera_spec
from chi0.deploy.robots.robot import make_robot
from chi0.recipe.parts import (
    estimator_advantage_fn,
    make_deploy_runner,
    make_wallclock_runner,
    run_dagger_evidence_seeds,
)


class _SlipProb(argparse.Action):
    def __call__(self, parser, namespace, values, option_string=None):
        namespace.perturb = f"slip_prob={values}"


def _evidence(args: argparse.Namespace) -> int:
    cfg = EvidenceConfig(task=args.task, arms=tuple(a for a in args.arms.split(",") if a), slip_prob=args.slip_prob,
                         heuristic_episodes=args.heuristic_episodes)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    run_dagger_evidence_seeds(args.demos, args.work, seeds, cfg, train_steps=args.train_steps, trials=args.trials,
                              buffer=args.buffer, request_every=args.request_every or None)
    return 0


def _run_human(args: argparse.Namespace) -> int:
    """Standard DAgger on a real robot: the policy drives, a key hands control to --teleop."""
    if args.mode != "standard" or not args.policy or not args.teleop:
        raise ValueError("--robot (a real robot) needs --mode standard --policy CKPT --teleop ROBOT")
    cfg = HumanDaggerConfig(episodes=args.episodes, max_steps=args.max_policy_steps or 3000,
                            prompt=args.prompt or "", max_delta=args.max_delta or 0.05,
                            image_dtype=args.image_format,
                            detector=DetectorConfig(patience=args.patience, max_failed_grasps=args.max_failed_grasps))
    advantage_fn = estimator_advantage_fn(args.estimator) if args.estimator else None
    robot = make_robot(args.robot, cameras=parse_camera_spec(args.camera) or None, prompt=args.prompt)
    teleop = make_robot(args.teleop)
    policy = load_wallclock_policy(args.policy, seed=args.seed)  # a checkpoint infers in a child process
    runner = make_wallclock_runner(args.buffer, args.max_delta or 0.05, rate=args.rate)
    try:
        with KeyboardEvents({**DEFAULT_KEYMAP, args.key_toggle: Event.TAKEOVER}) as events:
            collect_human(args.out, robot, teleop, policy, runner, cfg, events=events, advantage_fn=advantage_fn)
    finally:
        if hasattr(policy, "close"):
            policy.close()
    return 0


def _run(args: argparse.Namespace) -> int:
    if args.robot and not args.robot.startswith("sim:"):
        return _run_human(args)
    if args.robot:
        args.task = args.robot.removeprefix("sim:")

    perturbations = parse_perturb(args.perturb)
    cfg = DaggerCollectConfig(
        task=args.task, mode=args.mode, episodes=args.episodes, seed=args.seed, prompt=args.prompt,
        obs="state" if args.no_images else "pixels",
        cameras=tuple(c for c in args.cameras.split(",") if c), image_dtype=args.image_format,
        perturbations=perturbations,
        failure_states=tuple(s for s in args.failure_states.split(",") if s) if args.failure_states else None,
        max_policy_steps=args.max_policy_steps, max_expert_steps=args.max_expert_steps,
        keep_failed=args.keep_failed, only_interventions=args.only_interventions,
        detector=DetectorConfig(patience=args.patience, max_failed_grasps=args.max_failed_grasps))
    policy = runner = None
    if args.mode == "standard":
        if not args.policy:
            raise ValueError("--mode standard needs --policy CKPT (a chi0 checkpoint folder or ws://HOST:PORT)")

        policy = load_any_policy(args.policy, seed=args.seed)

        runner = make_deploy_runner(args.buffer, args.latency, 0.2 if args.max_delta is None else args.max_delta,
                                    args.request_every or None)
    elif args.policy:
        raise ValueError("--policy is only used with --mode standard (heuristic DAgger runs no policy)")
    collect(args.out, cfg, policy=policy, runner=runner)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dagger", help="collect DAgger data (heuristic failure-state starts or policy + expert)")
    dsub = p.add_subparsers(dest="dagger_command", metavar="COMMAND")
    c = dsub.add_parser("collect", help="record DAgger episodes from the simulated benchmark into a dataset")
    c.add_argument("--mode", choices=("heuristic", "standard"), default="heuristic")
    c.add_argument("--policy", default=None, help="standard mode: checkpoint folder or ws://HOST:PORT")
    c.add_argument("--task", default="transfer_cube")
    c.add_argument("--robot", default=None,
                   help="a real robot (e.g. piper:left=can_l,right=can_r): human DAgger with --teleop; "
                        "sim:<task> = --task")
    c.add_argument("--teleop", default=None,
                   help="real robot: the teleoperation source read as a Robot (e.g. piper:left=can_l2,leader=1)")
    c.add_argument("--camera", default=None, metavar="NAME=DEVICE,...", help="real robot: cameras to record")
    c.add_argument("--estimator", default=None, metavar="DIR",
                   help="real robot: Stage Advantage estimator folder that judges progress for the detector")
    c.add_argument("--key-toggle", default=" ",
                   help="real robot: a key (e.g. a pedal's) that also toggles intervention; space/t do by default")
    c.add_argument("--rate", type=float, default=None, help="real robot: control rate in Hz (default robot's)")
    c.add_argument("--episodes", type=int, default=10)
    c.add_argument("--out", required=True, help="dataset folder (appended to if it exists)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--prompt", default=None, help="task string stored per frame (default: the sim demonstrations' prompt)")
    c.add_argument("--cameras", default="top", help="comma-separated sim cameras to record")
    c.add_argument("--no-images", action="store_true", help="record state only (no cameras)")
    c.add_argument("--image-format", choices=("video", "image"), default="video")
    add_perturb(c)
    c.add_argument("--slip-prob", type=float, dest="perturb", default=None, help=argparse.SUPPRESS,
                   action=_SlipProb)  # the older spelling of --perturb slip_prob=P
    c.add_argument("--failure-states", default=None, help="heuristic: comma-separated subset of the library")
    c.add_argument("--max-policy-steps", type=int, default=None, help="default: the task's episode length")
    c.add_argument("--max-expert-steps", type=int, default=None, help="default: the task's episode length")
    c.add_argument("--patience", type=int, default=125, help="ticks without progress before interrupting")
    c.add_argument("--max-failed-grasps", type=int, default=10, help="interrupt after more failed grasps than this")
    c.add_argument("--keep-failed", action="store_true", help="keep episodes whose correction did not succeed")
    c.add_argument("--only-interventions", action="store_true", help="standard: drop episodes the policy solved")
    c.add_argument("--buffer", default="smoothing", help="deploy action buffer (see chi0 deploy --help)")
    c.add_argument("--latency", type=int, default=0, help="injected inference delay in control ticks")
    c.add_argument("--max-delta", type=float, default=None,
                   help="safety: max joint change per tick (default 0.2 in sim, 0.05 on a real robot, where it "
                        "also ramps every hand-over)")
    c.add_argument("--request-every", type=int, default=0,
                   help="control ticks between policy requests (0 = back-to-back, as chi0 deploy)")
    c.set_defaults(handler=_run)
    e = dsub.add_parser("evidence", help="train/evaluate demos vs +heuristic/+standard DAgger vs mirror/time-scale")
    e.add_argument("--demos", required=True, help="demonstration dataset (e.g. from chi0 sim collect)")
    e.add_argument("--work", required=True, help="folder for datasets, checkpoints, evaluations, the result")
    e.add_argument("--task", default="transfer_cube")
    e.add_argument("--arms", default="demos,heuristic,standard,mirror,time_scale")
    e.add_argument("--slip-prob", type=float, default=0.02, help="per held control tick")
    e.add_argument("--heuristic-episodes", type=int, default=10)
    e.add_argument("--train-steps", type=int, default=2000)
    e.add_argument("--trials", type=int, default=10)
    e.add_argument("--buffer", default="smoothing")
    e.add_argument("--seeds", default="0", help="training seeds, e.g. 0,1,2: one run each in WORK/seed_<s>, "
                                               "trials pooled in WORK/dagger_evidence.*")
    e.add_argument("--request-every", type=int, default=10,
                   help="control ticks between policy requests (10 = 5 Hz at 50 Hz; 0 = back-to-back)")
    e.set_defaults(handler=_evidence)
    p.set_defaults(handler=lambda a: p.print_help() or 2)
