"""Deploy speed figures, each against a baseline measured in the same process; prints ONE JSON line.

1. `integrate` µs per 50×14 chunk for every buffer (steady state: 8 actions popped between chunks),
   against Algorithm 1 written with plain Python lists (`smoothing_reference`) — target ≥ 10×.
2. Control-loop period jitter p50/p99/max at 100 Hz while a flow-matching policy infers
   concurrently in a child process (`chi0 deploy`'s default) against the bare loop (the same loop
   with no inference), rounds interleaved and pooled (`--rounds`, default 5), without and with
   another process keeping one core busy (`--load`). The figure is what inference *adds*:
   `added_p99_ms` = p99(child process) − p99(bare loop) with the busy core — target ≤ 0.5 ms. (An
   absolute p99 ≤ 1 ms cannot be shown on a shared VM: there the bare loop alone misses it.)
   `--modes all` adds in process (a thread) and a `chi0 serve` subprocess, as before.
3. Server round trip for the reference observation (14-d state + three 224×224 images) against a
   bare websocket echo server replying with bytes of the same size, rounds interleaved — target ≤ 1.2×.

Usage: .venv/bin/python benchmarks/bench_deploy.py [--quick] [--load both|on|off] [--rounds 5] [--modes all]
                                                   [--realtime] [--only-jitter]
       .venv/bin/python benchmarks/bench_deploy.py --only-roundtrip [--rounds-roundtrip 7]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from chi0.deploy import (
    BUFFERS,
    AsyncRuntime,
    KinematicRobot,
    SafetyConfig,
    SafetyLayer,
    make_buffer,
    smoothing_reference,
)
from chi0.deploy.serve.client import WebsocketPolicy
from chi0.deploy.serve.codec import packb

H, A, K = 50, 14, 8


def bench_integrate(reps: int) -> dict:
    rng = np.random.default_rng(0)
    chunks = rng.standard_normal((64, H, A)).astype(np.float32)
    out: dict = {}
    for name in BUFFERS:
        buf = make_buffer(name)
        buf.integrate(chunks[0])
        times = []
        for r in range(reps):
            for _ in range(K):
                buf.pop()
            c = chunks[r % 64]
            obs_step = buf.t - K
            t0 = time.perf_counter()
            buf.integrate(c, obs_step=obs_step)
            times.append(time.perf_counter() - t0)
        out[name] = 1e6 * statistics.median(times)
    lists = [c.tolist() for c in chunks]
    buf_l, k = lists[0], 0
    last = None
    times = []
    for r in range(reps):
        for _ in range(K):  # pop K
            last = buf_l.pop(0) if buf_l else last
            k += 1
        t0 = time.perf_counter()
        buf_l, k = smoothing_reference(buf_l, k, lists[r % 64], 8, 8, last)
        times.append(time.perf_counter() - t0)
    ref_us = 1e6 * statistics.median(times)
    return {"integrate_us": out, "integrate_reference_python_us": ref_us,
            "smoothing_speedup_vs_python": ref_us / out["smoothing"]}


def tiny_policy(folder: Path):
    import torch

    from chi0.policy import FlowMatchingPolicy, PolicyConfig, load_policy, save_checkpoint, unit_stats

    torch.set_num_threads(1)
    cfg = PolicyConfig(state_dim=A, action_dim=A, chunk_length=H, num_steps=10)  # the default-size model
    stats = unit_stats(A)
    save_checkpoint(FlowMatchingPolicy(cfg, stats=stats), folder)
    return load_policy(folder, seed=0)


def _serve_subprocess(ckpt: Path):
    """`chi0 serve` in its own process, as deployed: inference never competes for this process's GIL."""
    import os
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, OMP_NUM_THREADS="1", CHI0_NO_PROGRESS="1")
    proc = subprocess.Popen([sys.executable, "-m", "chi0", "serve", "--policy", str(ckpt), "--port", str(port)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return proc, port
        except OSError:
            time.sleep(0.2)
    proc.kill()
    raise RuntimeError("chi0 serve did not start")


class _BusyCore:
    """Another process keeping one core busy (a camera driver, a logger...) while the loop runs."""

    def __enter__(self):
        import subprocess
        import sys

        self.proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        time.sleep(0.5)
        return self

    def __exit__(self, *exc):
        self.proc.kill()
        self.proc.wait()


ADDED_P99_TARGET_MS = 0.5
RATIO_MODES = ("no_inference", "child_process")


def bench_jitter(policy, ckpt: Path, ticks: int, load: str, realtime: bool, rounds: int = 1,
                 modes_wanted: tuple[str, ...] | None = RATIO_MODES) -> dict:
    """p50/p99/max period jitter at 100 Hz: no inference (baseline), in-process thread, child process
    (`chi0 deploy`'s default) and a `chi0 serve` subprocess, without and/or with a busy core.

    With `rounds` > 1 the modes run interleaved, round after round, and each figure pools the
    periods of all its rounds: on a shared machine a burst of someone else's load then hits every
    mode alike instead of whichever ran at that moment."""
    from chi0.deploy.serve.inference_process import ProcessPolicy, ProcessPolicyConfig

    period = 0.01

    def loop(pol, rt_prio: int | None = None) -> tuple[np.ndarray, dict]:
        robot = KinematicRobot(np.zeros(A, np.float32), control_rate_hz=100)
        rt = AsyncRuntime(pol, robot, make_buffer("smoothing"), safety=SafetyLayer(SafetyConfig(max_delta=None)),
                          realtime_priority=rt_prio)
        res = rt.run(max_steps=ticks)
        s = res.summary()
        return np.diff(res.tick_times), {k: s.get(k) for k in ("requests", "latency_median_ms")}

    class Idle:  # a policy that is never ready: the same loop with no inference at all (baseline)
        metadata = policy.metadata

        def predict_chunk(self, *a, **k):
            raise ConnectionError("idle")

    every = modes_wanted is None
    child = ProcessPolicy(ProcessPolicyConfig(checkpoint=str(ckpt)))  # the default: SCHED_IDLE child
    child_batch = ProcessPolicy(ProcessPolicyConfig(checkpoint=str(ckpt), sched="batch")) if every else None
    proc, port = _serve_subprocess(ckpt) if every else (None, None)
    client = WebsocketPolicy(f"ws://127.0.0.1:{port}") if every else None
    modes = [("no_inference", Idle(), None), ("child_process", child, None)]
    if every:
        modes += [("inprocess", policy, None), ("child_process_batch", child_batch, None), ("serve", client, None)]
    if realtime:
        modes += [("inprocess_realtime", policy, 10)] + ([("serve_realtime", client, 10)] if every else [])
    out: dict = {"jitter_rounds": rounds, "jitter_ticks_per_round": ticks}
    try:
        for loaded in {"both": (False, True), "on": (True,), "off": (False,)}[load]:
            suffix = "_load" if loaded else ""
            periods: dict[str, list[np.ndarray]] = {name: [] for name, _, _ in modes}
            extra: dict[str, dict] = {}
            ctx = _BusyCore() if loaded else contextlib.nullcontext()
            with ctx:
                for _ in range(rounds):
                    for name, pol, prio in modes:
                        dt, extra[name] = loop(pol, prio)
                        periods[name].append(dt)
            for name, _, _ in modes:
                dt = np.concatenate(periods[name])
                jit = np.abs(dt - period) * 1000
                per_round = [float(np.percentile(np.abs(d - period) * 1000, 99)) for d in periods[name]]
                out[f"jitter_{name}{suffix}"] = {
                    "jitter_p50_ms": float(np.percentile(jit, 50)), "jitter_p99_ms": float(np.percentile(jit, 99)),
                    "jitter_max_ms": float(jit.max()), "rate_hz": float(1.0 / dt.mean()),
                    "jitter_p99_ms_per_round": per_round, **extra[name]}
            bare, inferring = out[f"jitter_no_inference{suffix}"], out[f"jitter_child_process{suffix}"]
            key = "added_p99_ms" if loaded else "added_p99_ms_no_load"
            out[key] = inferring["jitter_p99_ms"] - bare["jitter_p99_ms"]
            out[f"{key}_per_round"] = [round(c - b, 4) for c, b in zip(inferring["jitter_p99_ms_per_round"],
                                                                       bare["jitter_p99_ms_per_round"])]
        if "added_p99_ms" in out:
            out["added_p99_target_ms"] = ADDED_P99_TARGET_MS
            out["added_p99_met"] = out["added_p99_ms"] <= ADDED_P99_TARGET_MS
    finally:
        for c in (client, child, child_batch):
            if c is not None:
                c.close()
        if proc is not None:
            proc.terminate()
            proc.wait(10)
    return out


ROUNDTRIP_SERVERS = """
import asyncio, sys, threading
import numpy as np
from websockets.asyncio.server import serve
from chi0.policy.scripted import ReplayPolicy
from chi0.deploy.serve.server import PolicyServer, ServerConfig
chunk = np.random.default_rng(0).standard_normal((1, 50, 14)).astype(np.float32)
echo_reply = b"\\x00" * int(sys.argv[1])

async def echo(ws):
    await ws.send(b"meta")
    async for _ in ws:
        await ws.send(echo_reply)

async def main():
    server = await serve(echo, "127.0.0.1", 0, compression=None, max_size=None)
    policy = PolicyServer(ReplayPolicy(chunk), ServerConfig(port=0)).start()
    print(next(iter(server.sockets)).getsockname()[1], policy.port, flush=True)
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)  # until the parent closes stdin

asyncio.run(main())
"""


def bench_roundtrip(reps: int, rounds: int = 7) -> dict:
    """Median round trip of the reference observation through `PolicyServer` (a `ReplayPolicy`, so
    the figure is the server's own cost) against a bare websocket echo answering bytes of the reply's
    size. Both servers run in one child process (as `chi0 serve` runs in its own: the client's threads
    never contend for the servers' GIL) and stay up; `rounds` rounds alternate between them (which
    goes first alternates too), so a burst of someone else's load hits both alike. The figure is the
    median of the per-round ratios, with their spread."""
    import subprocess
    import sys

    from websockets.sync.client import connect

    rng = np.random.default_rng(0)
    obs = {"observation.state": rng.standard_normal(A).astype(np.float32), "task": "fold the towel"}
    for cam in ("top_head", "hand_left", "hand_right"):
        obs[f"observation.images.{cam}"] = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    chunk = rng.standard_normal((H, A)).astype(np.float32)
    request = packb(obs)
    reply_size = len(packb({"actions": chunk, "server_timing": {"infer_ms": 0.01, "prev_total_ms": 0.01}}))
    servers = subprocess.Popen([sys.executable, "-c", ROUNDTRIP_SERVERS, str(reply_size)], stdin=subprocess.PIPE,
                               stdout=subprocess.PIPE, text=True)

    def time_rt(ws) -> float:
        ts = []
        for _ in range(reps):
            t0 = time.perf_counter()
            ws.send(request)
            ws.recv()
            ts.append(time.perf_counter() - t0)
        return 1000 * statistics.median(ts)

    echo_ms: list[float] = []
    chi0_ms: list[float] = []
    try:
        echo_port, chi0_port = servers.stdout.readline().split()
        with connect(f"ws://127.0.0.1:{echo_port}", compression=None, max_size=None) as e_ws, \
                connect(f"ws://127.0.0.1:{chi0_port}", compression=None, max_size=None) as c_ws:
            for ws in (e_ws, c_ws):
                ws.recv()
                for _ in range(20):  # warm-up (the server also learns that the replay policy is fast)
                    ws.send(request)
                    ws.recv()
            for r in range(rounds):
                pair = [(e_ws, echo_ms), (c_ws, chi0_ms)]
                for ws, out in pair if r % 2 == 0 else pair[::-1]:
                    out.append(time_rt(ws))
    finally:
        servers.stdin.close()
        try:
            servers.wait(10)
        except subprocess.TimeoutExpired:
            servers.kill()
    ratios = [c / e for c, e in zip(chi0_ms, echo_ms)]
    echo_med, chi0_med = statistics.median(echo_ms), statistics.median(chi0_ms)
    return {"request_bytes": len(request), "roundtrip_rounds": rounds, "roundtrip_reps_per_round": reps,
            "roundtrip_echo_ms": echo_med, "roundtrip_chi0_ms": chi0_med,
            "server_overhead_ms": chi0_med - echo_med, "server_vs_echo_ratio": statistics.median(ratios),
            "server_vs_echo_ratio_min": min(ratios), "server_vs_echo_ratio_max": max(ratios),
            "server_vs_echo_ratios": [round(x, 3) for x in ratios]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    ap.add_argument("--load", choices=("both", "on", "off"), default="both",
                    help="jitter runs with another process keeping one core busy: both (default), on, off")
    ap.add_argument("--realtime", action="store_true", help="also run in-process and serve at SCHED_FIFO 10")
    ap.add_argument("--only-jitter", action="store_true", help="skip the integrate and round-trip figures")
    ap.add_argument("--only-roundtrip", action="store_true", help="only the server round-trip figures")
    ap.add_argument("--rounds", type=int, default=5, help="jitter: interleaved rounds per mode, periods pooled (≥ 5)")
    ap.add_argument("--modes", choices=("ratio", "all"), default="ratio",
                    help="jitter: ratio = bare loop and child process (added_p99_ms); all = also in process, "
                         "SCHED_BATCH child and chi0 serve")
    ap.add_argument("--rounds-roundtrip", type=int, default=7,
                    help="round trip: interleaved rounds of server and echo; the ratio is the median of theirs")
    args = ap.parse_args()
    figures: dict = {"bench": "deploy"}
    if args.only_roundtrip:
        figures.update(bench_roundtrip(20 if args.quick else 200, 3 if args.quick else args.rounds_roundtrip))
        print(json.dumps(figures))
        return
    if not args.only_jitter:
        figures.update(bench_integrate(300 if args.quick else 3000))
    with tempfile.TemporaryDirectory() as tmp:
        policy = tiny_policy(Path(tmp) / "ckpt")
        figures.update(bench_jitter(policy, Path(tmp) / "ckpt", 200 if args.quick else 1000, args.load,
                                    args.realtime, args.rounds, RATIO_MODES if args.modes == "ratio" else None))
    if not args.only_jitter:
        figures.update(bench_roundtrip(20 if args.quick else 200, 3 if args.quick else args.rounds_roundtrip))
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
