"""`chi0 eval`: log trials, report metrics, run simulated trials (logic lives in `chi0.eval`)."""

from __future__ import annotations

import argparse
import json

from chi0.cli.args import add_backend_args, backend_args, int_at_least, positive_int
from chi0.cli.perturb import add_perturb, parse_perturb
from chi0.deploy.buffers import BUFFERS
from chi0.eval.compare import claim_verdict, compare_variants
from chi0.eval.records import log_trial, read_records
from chi0.eval.report import report_from_files
from chi0.eval.rubrics import RubricSet, builtin_rubrics, load_rubric
from chi0.eval.shards import run_sim_trials_on
from chi0.eval.sim import NO_PROGRESS_S, SimTrialConfig


def _bool(text: str) -> bool:
    value = text.strip().lower()
    if value in ("1", "true", "yes", "y", "success", "s"):
        return True
    if value in ("0", "false", "no", "n", "fail", "failure", "f"):
        return False
    raise argparse.ArgumentTypeError(f"--success expects yes/no (or true/false, 1/0), got {text!r}")


def _milestones(values: list[str] | None) -> list[str]:
    out: list[str] = []
    for value in values or []:
        out.extend(m.strip() for m in value.split(",") if m.strip())
    return out


def _run_log(args: argparse.Namespace) -> int:
    milestones = _milestones(args.milestone)
    rubrics = RubricSet.from_files(args.rubric or [])
    rubric = rubrics.get(args.task)
    if rubric is not None:
        rubric.check_milestones(milestones, where=f"chi0 eval log --task {args.task}")
    extra = json.loads(args.extra) if args.extra else None
    if extra is not None and not isinstance(extra, dict):
        raise ValueError(f"--extra must be a JSON object, got {args.extra!r}")
    record = log_trial(args.records, task=args.task, variant=args.variant, success=args.success,
                       duration_s=args.duration, retries=args.retries, milestones=milestones,
                       notes=args.notes, seed=args.seed, score=args.score, extra=extra, check_rubric=False)
    score = f", score={rubric.score(record.milestones):g}" if rubric is not None else ""
    print(f"eval log: appended to {args.records}: task={record.task}, variant={record.variant}, "
          f"success={record.success}, duration_s={record.duration_s:g}, retries={record.retries}{score}")
    return 0


def _run_report(args: argparse.Namespace) -> int:
    variants = [v.strip() for v in args.variants.split(",") if v.strip()] if args.variants else None
    result = report_from_files(args.records, args.out, rubric_files=args.rubric or [], variants=variants,
                               plots=not args.no_plots)
    print(result["summary"])
    return 0


def _run_compare(args: argparse.Namespace) -> int:
    records = [r for path in args.records for r in read_records(path)]
    comps = compare_variants(records, args.a, args.b, task=args.task)
    for c in comps:
        print(c.format())
    print(f"eval compare: {args.a} better than {args.b} on every metric: {claim_verdict(comps)} "
          f"(paired over {comps[0].n_trials} trial seeds)")
    return 0


def _run_rubrics(args: argparse.Namespace) -> int:
    rubrics = [load_rubric(p) for p in args.files] if args.files else list(builtin_rubrics().values())
    for r in rubrics:
        alias = f" (also {', '.join(r.aliases)})" if r.aliases else ""
        print(f"{r.name}{alias}: {r.title}")
        for ms, credit in r.milestones.items():
            print(f"  {ms:32s} +{credit:g}")
    return 0


def _run_sim(args: argparse.Namespace) -> int:
    config = SimTrialConfig(task=args.task, buffer=args.buffer, latency=args.latency, trials=args.trials,
                            seed=args.seed, variant=args.variant, init=args.init, obs=args.obs,
                            max_delta=args.max_delta, perturbations=parse_perturb(args.perturb),
                            max_steps=args.max_steps, failure_state=args.failure_state, video=args.video,
                            indicator=args.indicator, cfg_scale=args.cfg_scale,
                            batch=1 if args.one_at_a_time else args.batch, env_workers=args.env_workers,
                            early_end=not args.no_early_end, no_progress_s=args.no_progress_s)
    result = run_sim_trials_on(args.policy, args.out, config, workers=args.workers, **backend_args(args))
    print(result["summary"])
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="evaluation protocol: log trials, report SR/throughput/retries/score")
    g = p.add_subparsers(dest="eval_command", metavar="SUBCOMMAND")
    p.set_defaults(handler=lambda a: (p.print_help(), 2)[1])

    lg = g.add_parser("log", help="append one trial record (real-robot operators, scripts)")
    lg.add_argument("--records", required=True, help="JSONL trial record file to append to")
    lg.add_argument("--task", required=True, help="task name, e.g. task_a or transfer_cube")
    lg.add_argument("--variant", required=True, help="what is being evaluated, e.g. baseline or chi0")
    lg.add_argument("--success", required=True, type=_bool, help="yes/no")
    lg.add_argument("--duration", required=True, type=float, help="operating time of the trial in seconds")
    lg.add_argument("--retries", type=int, default=0, help="action retries in the trial (default 0)")
    lg.add_argument("--milestone", action="append", metavar="NAME[,NAME...]",
                    help="milestone reached (repeat or comma-separate); checked against the task's rubric")
    lg.add_argument("--notes", default="", help="free-form notes")
    lg.add_argument("--seed", type=int, default=None)
    lg.add_argument("--score", type=float, default=None, help="score 0-100, only for tasks without a rubric")
    lg.add_argument("--extra", default=None, help="JSON object of further facts, e.g. '{\"operator\": \"ana\"}'")
    lg.add_argument("--rubric", action="append", metavar="FILE", help="custom rubric JSON (repeatable)")
    lg.set_defaults(handler=_run_log)

    rp = g.add_parser("report", help="table (markdown + JSON) and bar charts from trial records")
    rp.add_argument("records", nargs="+", help="JSONL trial record files")
    rp.add_argument("--out", required=True, help="report folder (report.md, report.json, <task>.png)")
    rp.add_argument("--rubric", action="append", metavar="FILE", help="custom rubric JSON (repeatable)")
    rp.add_argument("--variants", default=None, help="comma-separated variants to show, in this order")
    rp.add_argument("--no-plots", action="store_true", help="skip the PNG charts")
    rp.set_defaults(handler=_run_report)

    cp = g.add_parser("compare", help="paired comparison of two variants: difference, 95 % CI, detectable difference")
    cp.add_argument("records", nargs="+", help="JSONL trial record files (trials paired by their seed)")
    cp.add_argument("--a", required=True, help="variant claimed better")
    cp.add_argument("--b", required=True, help="variant it is compared against")
    cp.add_argument("--task", default=None, help="only this task's trials")
    cp.set_defaults(handler=_run_compare)

    rb = g.add_parser("rubrics", help="list the shipped rubrics, or validate rubric JSON files")
    rb.add_argument("files", nargs="*", help="rubric JSON files to validate and show")
    rb.set_defaults(handler=_run_rubrics)

    sm = g.add_parser("sim", help="run simulated trials of a policy and append trial records")
    sm.add_argument("--policy", required=True, help="chi0 checkpoint folder or ws://HOST:PORT policy server")
    sm.add_argument("--task", default="transfer_cube")
    sm.add_argument("--buffer", default="smoothing", metavar="NAME",
                    help=f"action buffer: {' | '.join(BUFFERS)} (aggregate:FN picks the aggregate function; "
                         "default: %(default)s)")
    sm.add_argument("--latency", type=int, default=0, help="injected inference delay in control steps")
    sm.add_argument("--trials", type=int, default=10)
    sm.add_argument("--out", required=True, help="JSONL trial record file to append to")
    sm.add_argument("--variant", default=None, help="variant label (default: <buffer>-d<latency>)")
    sm.add_argument("--seed", type=int, default=0, help="seed of the first trial; trial i uses seed+i")
    sm.add_argument("--init", default="default", choices=["default", "wide", "ood"])
    sm.add_argument("--obs", default=None, choices=["state", "pixels"],
                    help="observation mode (default: what the policy consumes)")
    sm.add_argument("--max-delta", type=float, default=0.2,
                    help="safety: largest joint change per control tick (as chi0 deploy)")
    add_perturb(sm, "--perturbations")
    sm.add_argument("--failure-state", default=None, help="start every trial in this designed failure state")
    sm.add_argument("--max-steps", type=int, default=None, help="episode step limit (default: the task's)")
    sm.add_argument("--batch", type=int, default=SimTrialConfig.batch,
                    help="environments run in lockstep, one batched policy call per tick (default %(default)s)")
    sm.add_argument("--env-workers", type=int_at_least(0), default=None, metavar="N",
                    help="step the lockstep environments in N worker processes (0: in this process; default: "
                         "workers only where cores are free and the run is long enough to pay; the same records)")
    sm.add_argument("--one-at-a-time", action="store_true",
                    help="run trials one after another (--batch 1): the same records, slower")
    sm.add_argument("--workers", type=positive_int, default=1,
                    help="split the trials into this many shards run in parallel on --backend "
                         "(default 1: all in this process); the same records")
    add_backend_args(sm, "trial shards")
    sm.add_argument("--indicator", choices=("positive", "negative", "none"), default=None,
                    help="advantage indicator (default: positive for an advantage-conditioned checkpoint, else none)")
    sm.add_argument("--cfg-scale", type=float, default=None, metavar="W",
                    help="classifier-free guidance weight for an advantage-conditioned checkpoint (default: none)")
    sm.add_argument("--video", type=int, default=0, metavar="K",
                    help="render the first K trials to MP4 files beside --out (default 0: none)")
    sm.add_argument("--no-early-end", action="store_true",
                    help="run every trial to success or its limit, even one that can no longer succeed (an object "
                         "off the table, no progress); the records still say where it would have ended")
    sm.add_argument("--no-progress-s", type=float, default=None, metavar="S",
                    help=f"end a trial after S simulated seconds without progress (default: the task's, "
                         f"{NO_PROGRESS_S:g} s, towel_fold 45 s; 0: never for that reason)")
    sm.set_defaults(handler=_run_sim)
