"""Soak: ≥ 1 M simulated control steps with random faults; flat memory, zero safety violations.

Every episode draws a buffer (all of `BUFFERS`), an injected delay (0–12 ticks) and runs
`run_simulated` on a `KinematicRobot` with the deploy safety layer, while the policy injects faults
at random: policy loss (`PolicyUnavailable`), timeouts, NaN and inf chunks, wrong shapes (wrong
action dim, 1-D, 3-D, ragged), empty and huge chunks. Every `--ws-every`-th episode goes through a
real `chi0 serve` websocket (`PolicyServer` + `WebsocketPolicy`, the server's policy faulting too,
so some requests get error frames) with camera images of `--image-size` in each observation, and in
a `--restart-prob` share of those episodes the server is killed at a random tick and restarted on
the same port a random 5–60 ticks later — so transport, reconnects and server start/stop soak too.

Checked on every executed action: finite, inside the joint limits, |Δ| per tick ≤ max_delta.
RSS (from /proc/self/statm) is taken after a warm-up (the first `--warmup` fraction of steps) and
at the end; the target is 0 violations and growth ≤ 5 %.

Prints ONE JSON line: steps, episodes, faults (by kind), violations (by kind), rss_start_mb,
rss_warm_mb, rss_end_mb, rss_growth_after_warmup, seconds.

Usage: .venv/bin/python benchmarks/soak.py [--steps 1000000] [--seed 0] [--ws-every 25]
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import os
import time
from collections import Counter

import numpy as np

from chi0.deploy import BUFFERS, KinematicRobot, SafetyConfig, SafetyLayer, make_buffer
from chi0.deploy.episode import EpisodeConfig, PolicyUnavailable, run_simulated
from chi0.policy.protocol import PolicyMetadata

A, H = 14, 50
LIMIT, MAX_DELTA = 1.0, 0.2
FAULTS = ("loss", "timeout", "nan", "inf", "wrong_dim", "one_d", "three_d", "ragged", "empty", "huge")
CAMERAS = ("top_head", "hand_left", "hand_right")


class CameraRobot(KinematicRobot):
    """A kinematic robot whose observations carry fresh uint8 camera frames (as a real camera's)."""

    def __init__(self, initial_state, image_size: int, rng: np.random.Generator) -> None:
        super().__init__(initial_state)
        self.image_size, self.rng = image_size, rng

    def observe(self) -> dict:
        obs = super().observe()
        base = int(self.rng.integers(256))
        for cam in CAMERAS:
            obs[f"observation.images.{cam}"] = np.full((self.image_size, self.image_size, 3), base, np.uint8)
        return obs


class ServerRestarts:
    """on_tick hook: kill the server at `kill_at`, start a fresh one on the same port at `back_at`."""

    def __init__(self, make_server, server, kill_at: int, back_at: int) -> None:
        self.make_server, self.server, self.kill_at, self.back_at = make_server, server, kill_at, back_at

    def __call__(self, t: int) -> None:
        if t == self.kill_at:
            self.server.stop()
        elif t == self.back_at:
            self.server = self.make_server()


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


class FaultyPolicy:
    """Smooth sine chunks indexed by the robot's step, with a fault instead of a chunk at `fault_rate`."""

    def __init__(self, rng: np.random.Generator, fault_rate: float, counts: Counter) -> None:
        self.rng, self.fault_rate, self.counts = rng, fault_rate, counts
        self.metadata = PolicyMetadata(action_dim=A, chunk_length=H, control_rate_hz=50.0, state_dim=A)
        self.phase = rng.uniform(0, 2 * np.pi, A).astype(np.float32)

    def _chunk(self, step: int, length: int = H) -> np.ndarray:
        t = (step + np.arange(length, dtype=np.float32))[:, None] * 0.02
        return (0.8 * np.sin(t + self.phase)).astype(np.float32)

    def predict_chunk(self, observation, *, prefix=None, delay=0, indicator=None):
        step = int(observation.get("step", 0))
        if self.rng.random() >= self.fault_rate:
            return self._chunk(step)
        kind = FAULTS[self.rng.integers(len(FAULTS))]
        self.counts[kind] += 1
        if kind == "loss":
            raise PolicyUnavailable("soak: injected policy loss")
        if kind == "timeout":
            raise TimeoutError("soak: injected timeout")
        chunk = self._chunk(step)
        if kind == "nan":
            chunk[self.rng.integers(H), self.rng.integers(A)] = np.nan
        elif kind == "inf":
            chunk[self.rng.integers(H)] = np.inf
        elif kind == "wrong_dim":
            chunk = chunk[:, : A - 3]
        elif kind == "one_d":
            chunk = chunk[0]
        elif kind == "three_d":
            chunk = chunk[None]
        elif kind == "ragged":
            return [[0.0] * A, [0.0] * (A - 1)]
        elif kind == "empty":
            chunk = chunk[:0]
        elif kind == "huge":
            chunk = self._chunk(step, int(self.rng.integers(500, 5000))) * 50.0  # long and far outside limits
        return chunk


def check(actions: np.ndarray, start: np.ndarray, violations: Counter) -> None:
    if actions.size == 0:
        return
    if not np.isfinite(actions).all():
        violations["non_finite"] += 1
    if np.abs(actions).max() > LIMIT + 1e-6:
        violations["outside_limits"] += 1
    prev = np.concatenate([start[None], actions[:-1]])
    if np.abs(actions - prev).max() > MAX_DELTA + 1e-5:
        violations["jump_above_max_delta"] += 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1_000_000)
    ap.add_argument("--episode-steps", type=int, default=400)
    ap.add_argument("--fault-rate", type=float, default=0.15, help="share of requests answered by a fault")
    ap.add_argument("--ws-every", type=int, default=25, help="every N-th episode through a websocket (0: never)")
    ap.add_argument("--image-size", type=int, default=224, help="camera side in websocket episodes (0: none)")
    ap.add_argument("--restart-prob", type=float, default=0.3, help="websocket episodes with a server restart")
    ap.add_argument("--warmup", type=float, default=0.05, help="fraction of steps before the RSS baseline")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    logging.disable(logging.ERROR)  # a million injected faults would otherwise be a million log lines
    rng = np.random.default_rng(args.seed)
    faults: Counter = Counter()
    violations: Counter = Counter()
    buffers = list(BUFFERS)
    server = client = None
    if args.ws_every:
        from chi0.deploy.serve.client import WebsocketPolicy
        from chi0.deploy.serve.server import PolicyServer, ServerConfig

        server_policy = FaultyPolicy(np.random.default_rng(args.seed + 1), args.fault_rate / 2, faults)
        server = PolicyServer(server_policy, ServerConfig(port=0)).start()
        port = server.port

        def make_server() -> PolicyServer:
            return PolicyServer(server_policy, ServerConfig(port=port)).start()

        client = WebsocketPolicy(server.url, timeout_s=10)
    t0 = time.perf_counter()
    rss_start = rss_mb()
    rss_warm = None
    steps = episodes = requests = failures = 0
    lower, upper = [-LIMIT] * A, [LIMIT] * A
    while steps < args.steps:
        name = buffers[episodes % len(buffers)]
        delay = int(rng.integers(0, 13))
        start = rng.uniform(-0.5, 0.5, A).astype(np.float32)
        safety = SafetyLayer(SafetyConfig(lower=lower, upper=upper, max_delta=MAX_DELTA, action_dim=A))
        over_ws = bool(args.ws_every) and episodes % args.ws_every == args.ws_every - 1
        robot = CameraRobot(start, args.image_size, rng) if over_ws and args.image_size else KinematicRobot(start)
        policy = client if over_ws else FaultyPolicy(rng, args.fault_rate, faults)
        restarts = None
        if over_ws and rng.random() < args.restart_prob:
            kill_at = int(rng.integers(1, args.episode_steps - 60))
            restarts = ServerRestarts(make_server, server, kill_at, kill_at + int(rng.integers(5, 61)))
            faults["server_restart"] += 1
        res = run_simulated(policy, robot, make_buffer(name), safety=safety, on_tick=restarts,
                            config=EpisodeConfig(delay=delay, max_steps=args.episode_steps, retry_after=2))
        if restarts is not None:
            server = restarts.server
        check(res.actions, start, violations)
        steps += res.steps
        requests += res.requests
        failures += res.failures
        episodes += 1
        if rss_warm is None and steps >= args.warmup * args.steps:
            gc.collect()
            rss_warm = rss_mb()
    if client is not None:
        client.close()
    if server is not None:
        server.stop()
    gc.collect()
    rss_end = rss_mb()
    rss_warm = rss_warm or rss_start
    print(json.dumps({
        "bench": "soak", "seed": args.seed, "steps": steps, "episodes": episodes, "requests": requests,
        "failed_requests": failures, "faults": sum(faults.values()), "faults_by_kind": dict(sorted(faults.items())),
        "violations": sum(violations.values()), "violations_by_kind": dict(violations),
        "rss_start_mb": round(rss_start, 1), "rss_warm_mb": round(rss_warm, 1), "rss_end_mb": round(rss_end, 1),
        "rss_growth_after_warmup": round((rss_end - rss_warm) / rss_warm, 4),
        "seconds": round(time.perf_counter() - t0, 1),
    }))


if __name__ == "__main__":
    main()
