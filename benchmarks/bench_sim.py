"""Benchmark of the simulated ALOHA benchmark: speed of both observation modes and the expert's
success / recovery rates. Prints ONE JSON line.

Speeds are measured in this process against two baselines run here too: raw MuJoCo stepping of
the same model along the same expert trajectory (actions written into ctrl, 10 physics substeps
per control step: the floor any env pays) and gym-aloha's own dm_control env (the reference
implementation, pixels at the same 96×128 size). On a shared machine compare the ratios.

    .venv/bin/python benchmarks/bench_sim.py                 # 100 episodes/task + 20/failure family
    .venv/bin/python benchmarks/bench_sim.py --episodes 20 --recovery-episodes 4 --workers 2
    .venv/bin/python benchmarks/bench_sim.py --episodes 0 --recovery-episodes 0   # speed only

towel_fold's expert quality (its episodes are ~20 s each) is benchmarks/bench_towel.py's.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


def _steps_per_s(fn, seconds: float = 2.0) -> float:
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        fn()
        n += 1
    return n / (time.perf_counter() - t0)


def _cpu_rates(fns: dict[str, object], rounds: int = 8, seconds: float = 0.5) -> dict[str, float]:
    """Steps per CPU-second of this process (what one core gives, whatever else loads the machine),
    the candidates measured in alternation and the median taken, so they see the same conditions."""
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            n, t0 = 0, time.process_time()
            while time.process_time() - t0 < seconds:
                fn()
                n += 1
            out[name].append(n / (time.process_time() - t0))
    return {k: float(np.median(v)) for k, v in out.items()}


def _replayer(task: str, actions: list[np.ndarray]):
    """One call = one state-mode env step along the recorded expert actions (reset at the end)."""
    from chi0.sim import make_env

    env = make_env(task)
    env.reset(seed=0)
    state = {"i": 0}

    def one() -> None:
        i = state["i"] % len(actions)
        if i == 0 and state["i"]:
            env.reset(seed=0)
        env.step(actions[i])
        state["i"] += 1

    return one


def _expert_actions(task: str = "transfer_cube", n: int = 150) -> list[np.ndarray]:
    """The expert's first `n` actions of seed 0 (replayed by the speed measurements)."""
    from chi0.sim import make_env, make_expert

    env = make_env(task)
    env.reset(seed=0)
    expert = make_expert(env)
    actions = []
    for _ in range(n):
        a = expert.act()
        actions.append(a)
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    return actions


def raw_mujoco_rate(seconds: float, actions: list[np.ndarray], task: str = "transfer_cube") -> float:
    """The physics floor: the same expert trajectory written straight into ctrl, 10 substeps each."""
    import mujoco

    from chi0.sim import make_env
    from chi0.sim.model import N_SUBSTEPS

    env = make_env(task)
    env.reset(seed=0)
    m, d = env.model, env.data
    start = env.get_state()
    state = {"i": 0}

    def one() -> None:
        i = state["i"] % len(actions)
        if i == 0:
            env.set_state(start)
        env.apply_action(actions[i].astype(np.float64))
        mujoco.mj_step(m, d, nstep=N_SUBSTEPS)
        state["i"] += 1

    return _steps_per_s(one, seconds)


def env_rate(obs: str, seconds: float, actions: list[np.ndarray], with_expert: bool = False,
             task: str = "transfer_cube") -> float:
    """Env steps/s replaying the expert trajectory (or with the expert computing each action)."""
    from chi0.sim import make_env, make_expert

    env = make_env(task, obs=obs, cameras=("top",), image_size=(96, 128))
    env.reset(seed=0)
    expert = make_expert(env)
    state = {"i": 0}

    def one() -> None:
        i = state["i"] % len(actions)
        if i == 0 and state["i"]:
            env.reset(seed=0)
            expert.reset()
        env.step(expert.act() if with_expert else actions[i])
        state["i"] += 1

    return _steps_per_s(one, seconds)


def gym_aloha_rate(seconds: float) -> float | None:
    try:
        from gym_aloha.env import AlohaEnv
    except Exception:  # pragma: no cover - optional baseline
        return None
    env = AlohaEnv("transfer_cube", obs_type="pixels", observation_width=128, observation_height=96)
    env.reset(seed=0)
    from gym_aloha.constants import START_ARM_POSE

    a = np.array([*START_ARM_POSE[:6], 1.0, *START_ARM_POSE[8:14], 1.0], dtype=np.float32)
    return _steps_per_s(lambda: env.step(a), seconds)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--episodes", type=int, default=100, help="default-init expert episodes per task")
    p.add_argument("--recovery-episodes", type=int, default=20, help="episodes per failure family")
    p.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    p.add_argument("--seconds", type=float, default=3.0, help="duration of each speed measurement")
    args = p.parse_args()
    os.environ.setdefault("CHI0_NO_PROGRESS", "1")
    from chi0.utils.gl import ensure_headless_gl

    ensure_headless_gl()
    from chi0.sim import FAILURE_STATES
    from chi0.sim.vector import expert_rollouts

    fig: dict[str, object] = {"bench": "sim"}
    actions = _expert_actions()
    raw = raw_mujoco_rate(args.seconds, actions)
    state = env_rate("state", args.seconds, actions)
    state_expert = env_rate("state", args.seconds, actions, with_expert=True)
    pixels = env_rate("pixels", args.seconds, actions)
    ref = gym_aloha_rate(args.seconds)
    # the long-horizon task: three cubes and a bin (more contacts), its own expert trajectory
    bin_actions = _expert_actions("handover_bin", 600)
    bin_raw = raw_mujoco_rate(args.seconds, bin_actions, task="handover_bin")
    bin_state = env_rate("state", args.seconds, bin_actions, task="handover_bin")
    # the garment task (flexcomp towel, 81 vertices): its expert's first 20 s, grasp, lift and fold included
    towel_actions = _expert_actions("towel_fold", 1000)
    cpu = _cpu_rates({"transfer_cube": _replayer("transfer_cube", actions),
                      "handover_bin": _replayer("handover_bin", bin_actions),
                      "towel_fold": _replayer("towel_fold", towel_actions)})
    fig.update({
        "raw_mujoco_steps_per_s": round(raw, 1),
        "state_steps_per_s": round(state, 1), "state_vs_raw_mujoco": round(state / raw, 3),
        "state_with_expert_steps_per_s": round(state_expert, 1),
        "pixels_96x128_steps_per_s": round(pixels, 1),
        "gym_aloha_pixels_96x128_steps_per_s": None if ref is None else round(ref, 1),
        "pixels_speedup_vs_gym_aloha": None if ref is None else round(pixels / ref, 2),
        "handover_bin_state_steps_per_s": round(bin_state, 1),
        "handover_bin_raw_mujoco_steps_per_s": round(bin_raw, 1),
        "handover_bin_state_vs_raw_mujoco": round(bin_state / bin_raw, 3),
        "state_steps_per_cpu_s": {k: round(v, 1) for k, v in cpu.items()},
        "handover_bin_vs_transfer_cube_per_cpu_s": round(cpu["handover_bin"] / cpu["transfer_cube"], 3),
        "towel_fold_vs_transfer_cube_per_cpu_s": round(cpu["towel_fold"] / cpu["transfer_cube"], 3),
        "targets_met": {"state_ge_500": state >= 500, "pixels_ge_40": pixels >= 40,
                        "handover_bin_state_ge_500_per_core": cpu["handover_bin"] >= 500,
                        "towel_fold_state_ge_100_per_core": cpu["towel_fold"] >= 100},
    })
    t0 = time.perf_counter()
    success, recovery, retries, seconds = {}, {}, {}, {}
    total = 0
    for task in ("transfer_cube", "insertion", "handover_bin", "transfer_cube_mirrored", "insertion_mirrored",
                 "handover_bin_mirrored"):
        if args.episodes <= 0:
            break
        n = args.episodes if not task.endswith("_mirrored") else max(1, args.episodes // 4)
        res = expert_rollouts(task, range(10_000, 10_000 + n), num_workers=args.workers)
        success[task] = round(float(np.mean([r.success for r in res])), 4)
        seconds[task] = round(float(np.mean([r.steps for r in res])) / 50.0, 2)
        total += n
    for task in ("transfer_cube", "insertion", "handover_bin"):
        recovery[task], retries[task] = {}, {}
        for name in FAILURE_STATES[task] if args.recovery_episodes > 0 else ():
            res = expert_rollouts(task, range(20_000, 20_000 + args.recovery_episodes), num_workers=args.workers,
                                  failure_state=name)
            recovery[task][name] = round(float(np.mean([r.success for r in res])), 4)
            retries[task][name] = round(float(np.mean([r.retries for r in res])), 3)
            total += args.recovery_episodes
    fig.update({"expert_success": success, "expert_mean_episode_seconds": seconds, "expert_recovery": recovery, "recovery_mean_retries": retries,
                "episodes": total, "episode_seconds": round(time.perf_counter() - t0, 1),
                "min_success_default": min(success.values(), default=None),
                "min_recovery": min((v for r in recovery.values() for v in r.values()), default=None)})
    print(json.dumps(fig))
    return 0


if __name__ == "__main__":
    sys.exit(main())
