"""Policy inference in a child process, so the control loop keeps time while chunks compute.

In one process a CPU-bound policy competes with the control thread for the GIL and, on a small
robot PC, for the same core at the same priority. `ProcessPolicy` loads the checkpoint in a child
process (spawned, never forked: torch and threads) that runs with one torch thread under
SCHED_IDLE (default; see `ProcessPolicyConfig.sched`), so the control loop preempts it the moment
it wakes. Observation arrays and the returned chunk cross through shared memory; only a
few bytes of control message go through a pipe. To the runtime it is an ordinary `Policy`: the
worker thread blocks on the pipe with the GIL released, so the control thread never waits for it.

When the child dies (killed, out of memory, a crash in native code) a watcher thread notices within
milliseconds and sets `lost`; `HoldOnLossBuffer` then drops the buffered actions — they were
planned by a policy that no longer runs — so the loop holds the last safe action from the next
tick. The next request restarts the child (`on_death="restart"`) or raises `InferenceDied`, which
stops the run (`on_death="exit"`), and the robot driver is closed by the caller.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import threading
from dataclasses import asdict, dataclass, field
from multiprocessing import shared_memory
from multiprocessing.connection import wait
from typing import Any

import numpy as np

from chi0.deploy.buffers import ActionBuffer
from chi0.deploy.episode import PolicyUnavailable
from chi0.policy.protocol import PolicyMetadata
from chi0.utils import get_logger

__all__ = ["HoldOnLossBuffer", "InferenceDied", "ProcessPolicy", "ProcessPolicyConfig"]

log = get_logger(__name__)

ON_DEATH = ("restart", "exit")
_ERRORS: dict[str, type[Exception]] = {"FileNotFoundError": FileNotFoundError, "ValueError": ValueError,
                                       "KeyError": KeyError}


class InferenceDied(RuntimeError):
    """The inference process died and `on_death="exit"` asked the run to stop."""


@dataclass(frozen=True)
class ProcessPolicyConfig:
    checkpoint: str = ""
    seed: int | None = 0
    nice: int = 10
    """Niceness added in the child: the control loop outranks inference for the CPU (no root needed)."""
    sched: str = "idle"
    """The child's Linux scheduling policy. `idle` (SCHED_IDLE): a CPU running only the child counts as
    idle, so the control loop's wake-up lands there and preempts it at once — inference gets every
    cycle the loop leaves, but yields to any other normal-priority work (on a machine saturated by
    other jobs it slows down). `batch` (SCHED_BATCH, nice'd): a fairer share, slower preemption.
    `normal`: unchanged."""
    torch_threads: int = 1
    on_death: str = "restart"
    start_timeout_s: float = 180.0
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    """Passed to `chi0.policy.load_policy` in the child (e.g. `cfg_scale`)."""

    def __post_init__(self) -> None:  # a ProcessPolicyConfig that exists is a valid one (chi0.utils.config)
        if self.sched not in ("idle", "batch", "normal"):
            raise ValueError(f"sched: expected 'idle', 'batch' or 'normal', got {self.sched!r}")
        if self.on_death not in ON_DEATH:
            raise ValueError(f"on_death: expected one of {ON_DEATH}, got {self.on_death!r}")


class _SharedArrays:
    """Named arrays at fixed offsets in one shared-memory block (the layout travels once by pipe)."""

    def __init__(self, layout: dict[str, tuple[int, tuple[int, ...], str]], name: str | None = None) -> None:
        self.layout = layout
        size = max([off + int(np.prod(shape)) * np.dtype(dt).itemsize for off, shape, dt in layout.values()] + [1])
        self.shm = shared_memory.SharedMemory(name=name, create=name is None, size=size)
        # views keep no reference into the block once closed; rebuilt per access is ~µs and safe
        self.views = {k: np.ndarray(shape, dtype=dt, buffer=self.shm.buf, offset=off)
                      for k, (off, shape, dt) in layout.items()}

    @staticmethod
    def plan(arrays: dict[str, np.ndarray]) -> dict[str, tuple[int, tuple[int, ...], str]]:
        layout, off = {}, 0
        for k, a in arrays.items():
            layout[k] = (off, tuple(a.shape), a.dtype.str)
            off += (a.nbytes + 63) // 64 * 64
        return layout

    def close(self, unlink: bool) -> None:
        self.views = {}
        self.shm.close()
        if unlink:
            self.shm.unlink()


def _child_main(conn: Any, cfg: dict[str, Any]) -> None:
    """The child: load the policy, then answer `predict` messages until the pipe closes."""
    # Ctrl-C is the parent's to handle (it holds and disables the robot); the child ends when the pipe closes.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    policies = {"idle": getattr(os, "SCHED_IDLE", None), "batch": getattr(os, "SCHED_BATCH", None)}
    if policies.get(cfg["sched"]) is not None:  # lowering one's own policy needs no privilege
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, policies[cfg["sched"]], os.sched_param(0))
    if cfg["nice"]:
        with contextlib.suppress(OSError):
            os.nice(int(cfg["nice"]))
    # imported here, after the scheduling settings: only the child loads torch's threads and the model
    import torch

    from chi0.policy import load_policy  # in the child only, as torch above

    torch.set_num_threads(int(cfg["torch_threads"]))

    try:
        policy = load_policy(cfg["checkpoint"], seed=cfg["seed"], **cfg["policy_kwargs"])
    except Exception as exc:  # the parent re-raises it: a bad checkpoint reads as it would in process
        conn.send(("failed", type(exc).__name__, str(exc)))
        return
    meta = policy.metadata
    out = _SharedArrays({"chunk": (0, (meta.chunk_length, meta.action_dim), "<f4")})
    conn.send(("ready", asdict(meta), out.shm.name))
    obs_shm: _SharedArrays | None = None
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:
                return
            if msg[0] == "layout":
                if obs_shm is not None:
                    obs_shm.close(unlink=False)
                obs_shm = _SharedArrays(msg[1], name=msg[2])
                continue
            _, seq, scalars, prefix, delay, indicator = msg
            assert obs_shm is not None
            obs = {k: v.copy() for k, v in obs_shm.views.items()}
            obs.update(scalars)
            try:
                chunk = np.asarray(policy.predict_chunk(obs, prefix=prefix, delay=delay, indicator=indicator),
                                   dtype=np.float32)
            except Exception as exc:
                conn.send(("error", seq, f"{type(exc).__name__}: {exc}"))
                continue
            if chunk.shape != out.views["chunk"].shape:
                conn.send(("error", seq, f"chunk shape {chunk.shape}, metadata says {out.views['chunk'].shape}"))
                continue
            out.views["chunk"][...] = chunk
            conn.send(("ok", seq))
    finally:
        if obs_shm is not None:
            obs_shm.close(unlink=False)
        out.close(unlink=False)


class ProcessPolicy:
    """A `Policy` whose `predict_chunk` runs in a child process (see the module docstring)."""

    def __init__(self, config: ProcessPolicyConfig) -> None:
        self.config = config  # validated when built
        self.lost = threading.Event()
        self.deaths = 0
        self.restarts = 0
        self._seq = 0
        self._ctx = mp.get_context("spawn")
        self._proc: Any = None
        self._conn: Any = None
        self._obs: _SharedArrays | None = None
        self._out: _SharedArrays | None = None
        self._meta: PolicyMetadata | None = None
        self._closing = False
        self._start()

    # -- process lifecycle -------------------------------------------------------------------------
    def _start(self) -> None:
        parent, child = self._ctx.Pipe()
        cfg = asdict(self.config)
        proc = self._ctx.Process(target=_child_main, args=(child, cfg), name="chi0-inference", daemon=True)
        proc.start()
        child.close()
        ready = wait([parent, proc.sentinel], timeout=self.config.start_timeout_s)
        if parent not in ready:
            proc.kill()
            raise RuntimeError(f"inference process for {self.config.checkpoint} did not start "
                               f"(exit code {proc.exitcode}); run `chi0 serve --policy` on it to see the error")
        try:
            reply = parent.recv()
        except EOFError:
            reply = ("failed", "RuntimeError", f"inference process exited with code {proc.exitcode} while loading "
                     "(its error is above; from a script, start it under `if __name__ == '__main__':`, "
                     "as spawned processes re-import the main module)")
        if reply[0] == "failed":
            proc.join(timeout=5)
            error = _ERRORS.get(reply[1], RuntimeError)
            raise error(reply[2])
        _, meta, out_name = reply
        meta["cameras"] = tuple(meta.get("cameras") or ())
        self._meta = PolicyMetadata(**meta)
        self._out = _SharedArrays({"chunk": (0, (self._meta.chunk_length, self._meta.action_dim), "<f4")},
                                  name=out_name)
        self._proc, self._conn = proc, parent
        if self._obs is not None:
            self._obs.close(unlink=True)
            self._obs = None
        self.lost.clear()
        threading.Thread(target=self._watch, args=(proc,), name="chi0-inference-watch", daemon=True).start()

    def _watch(self, proc: Any) -> None:
        wait([proc.sentinel])
        if self._closing or proc is not self._proc:
            return
        self.deaths += 1
        self.lost.set()
        log.error("inference process died (exit code %s); robot holding, %s", proc.exitcode,
                  "restarting inference" if self.config.on_death == "restart" else "stopping the run")

    def _ensure_alive(self) -> None:
        if self._proc is not None and self._proc.is_alive():
            return
        if self.config.on_death == "exit":
            raise InferenceDied(f"inference process died (exit code {self._proc.exitcode}); "
                                "stopped as asked (--on-inference-death exit)")
        self._drop_process()
        self.restarts += 1
        self._start()
        log.warning("inference process restarted (%d restart(s)); resuming", self.restarts)

    def _drop_process(self) -> None:
        if self._out is not None:
            self._out.close(unlink=True)  # the child made it; once it is dead, we clean it up
            self._out = None
        if self._conn is not None:
            self._conn.close()
        self._conn = None

    # -- Policy protocol -------------------------------------------------------------------------------
    @property
    def metadata(self) -> PolicyMetadata:
        assert self._meta is not None
        return self._meta

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def predict_chunk(self, observation: Any, *, prefix: np.ndarray | None = None, delay: int = 0,
                      indicator: str | None = None) -> np.ndarray:
        self._ensure_alive()
        arrays = {k: np.asarray(v) for k, v in observation.items() if isinstance(v, np.ndarray)}
        scalars = {k: v for k, v in observation.items() if not isinstance(v, np.ndarray)}
        layout = _SharedArrays.plan(arrays)
        if self._obs is None or self._obs.layout != layout:
            if self._obs is not None:
                self._obs.close(unlink=True)
            self._obs = _SharedArrays(layout)
            self._conn.send(("layout", layout, self._obs.shm.name))
        for k, a in arrays.items():
            self._obs.views[k][...] = a
        self._seq += 1
        self._conn.send(("predict", self._seq, scalars, None if prefix is None else np.asarray(prefix), int(delay),
                         indicator))
        while True:
            ready = wait([self._conn, self._proc.sentinel])
            if self._conn in ready:
                try:
                    reply = self._conn.recv()
                except EOFError:
                    break
                if reply[1] != self._seq:
                    continue
                if reply[0] == "error":
                    raise RuntimeError(f"inference process: {reply[2]}")
                assert self._out is not None
                return self._out.views["chunk"].copy()
            break
        # died mid-request: hold now (the watcher thread may not have run yet), then restart or stop
        self.lost.set()
        if self.config.on_death == "exit":
            raise InferenceDied(f"inference process died (exit code {self._proc.exitcode}) during a request; "
                                "stopped as asked (--on-inference-death exit)")
        raise PolicyUnavailable("inference process died during a request; restarting it")

    def close(self) -> None:
        self._closing = True
        if self._conn is not None:
            self._conn.close()
        if self._proc is not None:
            self._proc.join(timeout=5)
            if self._proc.is_alive():
                self._proc.kill()
        for shared in (self._obs, self._out):
            if shared is not None:
                with contextlib.suppress(FileNotFoundError):
                    shared.close(unlink=True)
        self._obs = self._out = None
        self._conn = None


class HoldOnLossBuffer:
    """Wraps an `ActionBuffer`: while `lost` is set, pending actions are dropped and `pop()` returns
    None (the loop then holds the last safe action); chunks integrate again once `lost` clears."""

    def __init__(self, inner: ActionBuffer, lost: threading.Event) -> None:
        self.inner = inner
        self.lost = lost
        self.held_for_loss = 0

    def pop(self) -> np.ndarray | None:
        if self.lost.is_set():
            if len(self.inner):
                self.inner.clear()
            self.held_for_loss += 1
        return self.inner.pop()

    def integrate(self, chunk: Any, *, obs_step: int | None = None) -> None:
        if not self.lost.is_set():
            self.inner.integrate(chunk, obs_step=obs_step)

    def __len__(self) -> int:
        return len(self.inner)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

