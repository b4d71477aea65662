"""Fuzz `chi0 serve` with ≥ 10k hypothesis-generated frames while a hostile client floods it and a
well-behaved openpi client keeps asking; prints ONE JSON line.

Three clients share one `chi0 serve` subprocess (as deployed) serving the default-size flow-matching
policy:

- the **fuzzer** sends `--frames` frames drawn (with a fixed `--seed`) from: random bytes; msgpack of
  nested junk; observation-shaped maps with mutated values (NaN, inf, 1e30, float64 1e300, wrong
  dtypes and shapes, CHW/HWC images, bogus `__ndarray__` maps whose bytes disagree with their
  shape); truncated valid requests; element bombs (lists of ints or empty maps);
- the **attacker** (its own process) sends `--bomb-mib` element bombs back to back for the whole
  run (31 MiB: issue 17's freeze; frames over the server's limit are refused with 1009 and the
  attacker reconnects);
- the **good client** is `openpi_client.WebsocketClientPolicy` asking every 20 ms.

Counted: crashes (server thread gone or /healthz not answering), unanswered frames (no reply within
30 s or the connection dropped without a limit's close code), non-finite actions received by any
client. The good client's p99 round trip with the attacker flooding (before the fuzzer starts) is
compared with its p99 measured alone just before (target ≤ 2×; during the fuzz it also queues
behind the fuzzer's valid requests on the one policy worker, reported separately); the server process's RSS is sampled throughout against the bound
documented in docs/deploy.md.

Usage: .venv/bin/python benchmarks/fuzz_server.py [--frames 10000] [--seed 0] [--quick] [--attack-rounds 5]
       .venv/bin/python benchmarks/fuzz_server.py --attack-only [--attack-rounds 5]   # the latency figure alone
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import msgpack
import numpy as np
from hypothesis import HealthCheck, Phase, given, seed, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from bench_deploy import _serve_subprocess, tiny_policy
from chi0.deploy.serve.codec import packb, unpackb

A, H = 14, 50
LIMIT_CLOSE_CODES = {1009, 1008, 1001}  # message too big, frame timeout, idle


# -- frame strategies ----------------------------------------------------------------------------
junk = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)
floats = st.sampled_from([0.0, 0.5, -1.0, np.nan, np.inf, -np.inf, 1e30, -3e38, 1e300])
dtypes = st.sampled_from(["<f4", "<f8", "<f2", "<i8", "|u1", "|b1", "<c8", "|O", "<U4", ">f4", "V8", "x"])


@st.composite
def arrays(draw) -> np.ndarray | dict:
    kind = draw(st.sampled_from(["state", "state64", "image", "chw", "bad_map", "odd_shape"]))
    if kind == "state":
        return np.full(draw(st.sampled_from([14, 13, 0, 1])), draw(floats), np.float32)
    if kind == "state64":
        return np.full(14, draw(floats), np.float64)
    if kind == "image":
        return np.zeros((draw(st.integers(1, 32)), draw(st.integers(1, 32)), 3), np.uint8)
    if kind == "chw":
        return np.zeros((3, 8, 8), draw(st.sampled_from([np.uint8, np.float32, np.int16])))
    if kind == "odd_shape":
        return np.zeros(draw(st.lists(st.integers(0, 4), max_size=9)), np.float32)
    return {b"__ndarray__": True, b"data": draw(st.binary(max_size=64)), b"dtype": draw(dtypes),
            b"shape": draw(st.lists(st.integers(-2, 2**40), max_size=10))}


keys = st.sampled_from(["observation.state", "state", "observation.environment_state", "images", "prefix", "delay",
                        "indicator", "prompt", "task", "observation/state", "observation.images.top", "x"])


@st.composite
def observations(draw) -> bytes:
    msg = {}
    for key in draw(st.lists(keys, max_size=6)):
        if key == "images":
            msg[key] = {draw(st.sampled_from(["top", "wrist"])): draw(arrays())}
        elif key in ("delay",):
            msg[key] = draw(st.one_of(st.integers(-5, 20_000), st.floats(), st.text(max_size=3)))
        elif key in ("indicator", "prompt", "task"):
            msg[key] = draw(st.one_of(st.sampled_from(["positive", "negative", None]), st.text(max_size=20), junk))
        else:
            msg[key] = draw(st.one_of(arrays(), junk))
    if draw(st.booleans()):
        msg["observation.state"] = np.full(14, draw(floats), draw(st.sampled_from([np.float32, np.float64])))
    return msgpack.packb(msg, default=_default, use_bin_type=True)


def _default(obj):
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
    raise TypeError(type(obj).__name__)


@st.composite
def truncated(draw) -> bytes:
    full = packb({"observation.state": np.zeros(14, np.float32), "task": "t",
                  "observation.images.top": np.zeros((16, 16, 3), np.uint8)})
    return full[: draw(st.integers(0, len(full) - 1))]


@st.composite
def bombs(draw) -> bytes:
    n = draw(st.integers(10_001, 300_000))
    return msgpack.packb({"x": [0] * n} if draw(st.booleans()) else {"x": [{}] * n})


frames = st.one_of(st.binary(max_size=256), junk.map(lambda v: msgpack.packb(v, use_bin_type=True)),
                   observations(), observations(), observations(), truncated(), bombs())


# -- clients -------------------------------------------------------------------------------------
class GoodClient:
    """openpi's own client asking every `period` s; records round trips and any non-finite action."""

    def __init__(self, port: int, period: float = 0.02) -> None:
        from openpi_client.websocket_client_policy import WebsocketClientPolicy

        self.client = WebsocketClientPolicy(host="127.0.0.1", port=port)
        self.period, self.times, self.non_finite, self.errors = period, [], 0, 0
        self._stop = threading.Event()

    def ask(self) -> None:
        t0 = time.perf_counter()
        try:
            reply = self.client.infer({"state": np.full(14, 0.1, np.float32), "prompt": "t"})
        except Exception:  # counted: a good client must never fail
            self.errors += 1
            return
        self.times.append(time.perf_counter() - t0)
        self.non_finite += int(not np.isfinite(reply["actions"]).all())

    def run(self, seconds: float | None = None, n: int | None = None) -> list[float]:
        self.times = []
        end = time.perf_counter() + (seconds or 1e9)
        while not self._stop.is_set() and time.perf_counter() < end and (n is None or len(self.times) < n):
            self.ask()
            time.sleep(self.period)
        return self.times

    def stop(self) -> None:
        self._stop.set()


ATTACKER = """
import sys, msgpack
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect
bomb = msgpack.packb({"x": [{}] * int(float(sys.argv[2]) * 1024 * 1024 - 16)})  # empty maps, 1 byte each
sent = refused = 0
while True:  # a frame over the server's limit closes the connection (1009): reconnect and go on
    with connect(sys.argv[1], max_size=None, compression=None, open_timeout=60) as ws:
        ws.recv(timeout=60)
        try:
            while True:
                ws.send(bomb)
                reply = ws.recv(timeout=120)
                sent += 1
                refused += isinstance(reply, str) and "elements" in reply
                print(sent, refused, flush=True)
        except (ConnectionClosed, OSError):  # closed with 1009, or reset while still sending
            sent += 1
            refused += 1
            print(sent, refused, flush=True)
"""


def proc_rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    except OSError:
        return float("nan")


def p99(xs: list[float]) -> float:
    return float(np.percentile(xs, 99)) * 1000 if xs else float("nan")


def _start_attacker(url: str, bomb_mib: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", ATTACKER, url, str(bomb_mib)], stdout=subprocess.PIPE, text=True)


def _stop_attacker(attack: subprocess.Popen) -> tuple[int, int]:
    """Kill the attacker; (bombs sent, bombs refused) from its last progress line."""
    attack.kill()
    lines = (attack.communicate(timeout=30)[0] or "").split()
    return (int(lines[-2]), int(lines[-1])) if len(lines) >= 2 else (0, 0)


def attack_rounds(url: str, server: subprocess.Popen, args: argparse.Namespace) -> dict:
    """The good client's p99 alone and with the attacker flooding, `--attack-rounds` times interleaved
    (alone, attacked, alone, attacked, ...), so a burst of other load on a shared machine hits both
    alike; the figure is the median of the per-round ratios, with their spread."""
    good = GoodClient(int(url.rsplit(":", 1)[1]))
    good.run(n=20)  # warm-up
    alone, attacked, ratios, bombs, refused = [], [], [], 0, 0
    rss_idle, rss_peak = proc_rss_mb(server.pid), 0.0
    for _ in range(args.attack_rounds):
        alone.append(p99(good.run(n=args.baseline_requests)))
        attack = _start_attacker(url, args.bomb_mib)
        time.sleep(2.0)  # let the flood start
        times = []
        while len(times) < args.baseline_requests:
            times += good.run(n=1)
            rss_peak = max(rss_peak, proc_rss_mb(server.pid))
        attacked.append(p99(times))
        sent, ref = _stop_attacker(attack)
        bombs, refused = bombs + sent, refused + ref
        ratios.append(attacked[-1] / alone[-1])
    return {"attack_rounds": args.attack_rounds, "requests_per_phase": args.baseline_requests,
            "attacker_bomb_mib": args.bomb_mib, "attacker_bombs": bombs, "attacker_bombs_refused": refused,
            "good_p99_unloaded_ms": [round(x, 2) for x in alone], "good_p99_under_attack_ms": [round(x, 2) for x in attacked],
            "good_p99_ratios": [round(x, 3) for x in ratios], "good_p99_ratio": round(statistics.median(ratios), 3),
            "good_p99_ratio_min": round(min(ratios), 3), "good_p99_ratio_max": round(max(ratios), 3),
            "good_latency_bound_held": bool(statistics.median(ratios) <= 2.0), "good_client_errors": good.errors,
            "good_client_non_finite": good.non_finite,
            "server_rss_idle_mb": round(rss_idle, 1), "server_rss_peak_mb": round(rss_peak, 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--baseline-requests", type=int, default=150)
    ap.add_argument("--bomb-mib", type=float, default=31.0,
                    help="attacker frame size in MiB (31: issue 17's; the server's limit is 8)")
    ap.add_argument("--quick", action="store_true", help="1000 frames (smoke run)")
    ap.add_argument("--attack-only", action="store_true",
                    help="only the good client's latency under attack, in --attack-rounds interleaved rounds")
    ap.add_argument("--attack-rounds", type=int, default=5)
    args = ap.parse_args()
    n_frames = 1000 if args.quick else args.frames
    with tempfile.TemporaryDirectory() as tmp:
        tiny_policy(Path(tmp) / "ckpt")  # the default-size flow policy of bench_deploy
        server, port = _serve_subprocess(Path(tmp) / "ckpt")
        url = f"ws://127.0.0.1:{port}"
        try:
            result = (attack_rounds(url, server, args) if args.attack_only
                      else {**run_fuzz(url, server, n_frames, args), "attack": attack_rounds(url, server, args)})
        finally:
            server.terminate()
            server.wait(30)
    print(json.dumps(result))


def run_fuzz(url: str, server: subprocess.Popen, n_frames: int, args: argparse.Namespace) -> dict:
    port = int(url.rsplit(":", 1)[1])
    rss_idle = proc_rss_mb(server.pid)
    good = GoodClient(port)
    baseline = list(good.run(n=args.baseline_requests))
    stop = threading.Event()
    attack = _start_attacker(url, args.bomb_mib)
    rss_peak = [rss_idle]

    def sample_rss() -> None:
        while not stop.is_set():
            rss_peak[0] = max(rss_peak[0], proc_rss_mb(server.pid))
            time.sleep(0.05)

    sampler = threading.Thread(target=sample_rss, daemon=True)
    sampler.start()
    time.sleep(2.0)  # let the flood start
    under_attack = list(good.run(n=args.baseline_requests))  # the attacker alone against the good client
    threads = [threading.Thread(target=good.run, daemon=True), sampler]
    good.times = []
    threads[0].start()
    counts = {"frames": 0, "answered": 0, "unanswered": 0, "actions": 0, "error_frames": 0,
              "closed_by_limit": 0, "non_finite_actions": 0}
    state = {"ws": None}

    def fresh() -> None:
        if state["ws"] is not None:
            state["ws"].close()
        state["ws"] = connect(url, max_size=None, compression=None)
        state["ws"].recv(timeout=30)

    fresh()
    t0 = time.perf_counter()

    @seed(args.seed)
    @settings(max_examples=n_frames, deadline=None, database=None, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(frame=frames)
    def fuzz(frame: bytes) -> None:
        counts["frames"] += 1
        try:
            state["ws"].send(frame)
            reply = state["ws"].recv(timeout=30)
        except ConnectionClosed as exc:
            if exc.rcvd is not None and exc.rcvd.code in LIMIT_CLOSE_CODES:
                counts["closed_by_limit"] += 1
            else:
                counts["unanswered"] += 1
            fresh()
            return
        except TimeoutError:
            counts["unanswered"] += 1
            fresh()
            return
        counts["answered"] += 1
        if isinstance(reply, str):
            counts["error_frames"] += 1
        else:
            actions = np.asarray(unpackb(reply)["actions"])
            counts["actions"] += 1
            counts["non_finite_actions"] += int(not np.isfinite(actions).all())

    fuzz()
    fuzz_s = time.perf_counter() - t0
    stop.set()
    good.stop()
    for th in threads:
        th.join(90)
    bombs, refused = _stop_attacker(attack)
    during = list(good.times)
    try:
        healthy = urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=10).read() == b"OK\n"
    except OSError:
        healthy = False
    crashes = int(not healthy or server.poll() is not None)
    state["ws"].close()
    ratio = p99(under_attack) / p99(baseline)
    return {
        "bench": "fuzz_server", "seed": args.seed, **counts, "crashes": crashes, "seconds": round(fuzz_s, 1),
        "attacker_bomb_mib": args.bomb_mib, "attacker_bombs": bombs, "attacker_bombs_refused": refused,
        "good_client_requests": len(during), "good_client_errors": good.errors,
        "good_client_non_finite": good.non_finite,
        "good_p50_unloaded_ms": round(statistics.median(baseline) * 1000, 2),
        "good_p99_unloaded_ms": round(p99(baseline), 2), "good_p99_under_attack_ms": round(p99(under_attack), 2),
        "good_p99_ratio": round(ratio, 3), "good_latency_bound_held": bool(ratio <= 2.0),
        "good_p99_during_fuzz_and_attack_ms": round(p99(during), 2),
        "server_rss_idle_mb": round(rss_idle, 1), "server_rss_peak_mb": round(rss_peak[0], 1),
    }


if __name__ == "__main__":
    main()
