"""Action buffers: how a stream of late, overlapping chunks becomes one action per control tick.

A chunking policy answers slower than the robot is controlled, so by the time a chunk arrives the
robot has already executed part of the previous one. Each strategy here is one answer to "what do
we execute now?" (DESIGN.md, Train-Deploy Alignment). All share one interface so the control loop,
the benchmark and the evidence runner never special-case a strategy:

- `integrate(chunk, obs_step=...)` takes a new float32 `[H, A]` chunk predicted from the observation
  taken at control tick `obs_step` (default: now);
- `pop()` advances the buffer's clock by one control tick and returns the action for it, or `None`
  when nothing is buffered (the loop then holds the last safe action);
- `needs_chunk()` says when the loop should request the next chunk, `pending()` returns the
  not-yet-executed actions (the prefix real-time chunking freezes), `uses_prefix` says whether the
  policy should get that prefix, and `blocking` says whether the robot waits during inference.

Everything is vectorised numpy on contiguous arrays; `smoothing.integrate` is one slice, one
broadcasted multiply-add and one concatenate.
"""

from __future__ import annotations

import abc
import functools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "AGGREGATE_FNS",
    "BUFFERS",
    "ActionBuffer",
    "AggregateBuffer",
    "NaiveAsyncBuffer",
    "RTCBuffer",
    "SmoothingBuffer",
    "SmoothingRTCBuffer",
    "SyncBuffer",
    "TemporalEnsemblingBuffer",
    "crossfade_weights",
    "make_buffer",
    "smoothing_reference",
]


def _as_chunk(chunk: Any, action_dim: int | None) -> np.ndarray:
    arr = np.asarray(chunk, dtype=np.float32)
    if arr.ndim != 2 or arr.shape[0] == 0:
        raise ValueError(f"chunk: expected a float32 [H, A] array with H >= 1, got shape {arr.shape}")
    if action_dim is not None and arr.shape[1] != action_dim:
        raise ValueError(f"chunk: expected action dim {action_dim} (from the first chunk), got shape {arr.shape}")
    return arr


@functools.lru_cache(maxsize=128)
def crossfade_weights(length: int) -> np.ndarray:
    """Algorithm 1 weights wᵢ = 1 − i/max(L−1, 1) for the old buffer, as a float32 `[L, 1]` column.

    Cached, but boundedly: overlap lengths follow the chunks a policy sends, and a long run with
    varying (or hostile, huge) chunk lengths must not keep one array per length ever seen.
    """
    w = (1.0 - np.arange(length, dtype=np.float64) / max(length - 1, 1)).astype(np.float32)[:, None]
    w.setflags(write=False)
    return w


class ActionBuffer(abc.ABC):
    """Base class: a queue of future actions with a control-tick clock.

    `t` counts control ticks (every `pop()`, also those that return `None`), so a chunk observed at
    tick `s` is `t − s` ticks stale when it is integrated at tick `t`.
    """

    name = "buffer"
    uses_prefix = False
    blocking = False

    def __init__(self) -> None:
        self.t = 0
        self.action_dim: int | None = None
        self.last_action: np.ndarray | None = None
        self.chunk_length: int | None = None
        self._buf = np.zeros((0, 0), dtype=np.float32)
        self._i = 0
        self.integrated = 0
        self.ignored = 0

    # -- queue helpers -------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._buf.shape[0] - self._i

    def pending(self) -> np.ndarray:
        """The actions not executed yet, float32 `[P, A]` (a copy)."""
        return self._buf[self._i :].copy()

    def _set(self, actions: np.ndarray) -> None:
        # always a private copy: a policy may reuse the array it returned
        self._buf = np.array(actions, dtype=np.float32, order="C", copy=True)
        self._i = 0

    def _prepare(self, chunk: Any, obs_step: int | None) -> tuple[np.ndarray, int]:
        arr = _as_chunk(chunk, self.action_dim)
        if self.action_dim is None:
            self.action_dim = arr.shape[1]
            self._buf = np.zeros((0, arr.shape[1]), dtype=np.float32)
        if self.chunk_length is None:
            self.chunk_length = arr.shape[0]
        stale = 0 if obs_step is None else self.t - int(obs_step)
        if stale < 0:
            raise ValueError(f"obs_step: {obs_step} is in the future of the buffer clock t={self.t}")
        return arr, stale

    # -- interface -----------------------------------------------------------------------------
    @abc.abstractmethod
    def integrate(self, chunk: Any, *, obs_step: int | None = None) -> None:
        """Merge a new chunk predicted from the observation taken at tick `obs_step` (default: now)."""

    def pop(self) -> np.ndarray | None:
        """Advance one control tick; return its action (float32 `[A]`) or None when empty."""
        self.t += 1
        if self._i >= self._buf.shape[0]:
            return None
        action = self._buf[self._i].copy()
        self._i += 1
        self.last_action = action
        return action

    def needs_chunk(self) -> bool:
        """Whether the loop should request a new chunk now (asynchronous buffers: always)."""
        return True

    def clear(self) -> None:
        """Drop the pending actions but keep the clock: the policy that planned them was lost."""
        self._buf = self._buf[:0]
        self._i = 0

    def reset(self) -> None:
        """Forget everything (a new episode)."""
        self.__init__(**self.params())  # type: ignore[misc]

    def params(self) -> dict[str, Any]:
        return {}

    def __repr__(self) -> str:
        p = ", ".join(f"{k}={v!r}" for k, v in self.params().items())
        return f"{type(self).__name__}({p})"


class SyncBuffer(ActionBuffer):
    """Synchronous inference: execute the chunk (or its first `execute` actions), then infer again.

    The robot waits (holds) while the policy computes, so nothing is stale and nothing is dropped.
    """

    name = "sync"
    blocking = True

    def __init__(self, execute: int | None = None) -> None:
        super().__init__()
        if execute is not None and execute < 1:
            raise ValueError(f"sync: execute must be >= 1 or None, got {execute}")
        self.execute = execute

    def params(self) -> dict[str, Any]:
        return {"execute": self.execute}

    def integrate(self, chunk: Any, *, obs_step: int | None = None) -> None:
        arr, _ = self._prepare(chunk, obs_step)
        self._set(arr[: self.execute] if self.execute else arr)
        self.integrated += 1

    def needs_chunk(self) -> bool:
        return len(self) == 0


class NaiveAsyncBuffer(ActionBuffer):
    """Switch to the newest chunk at once, dropping the head that is already in the past."""

    name = "naive_async"

    def integrate(self, chunk: Any, *, obs_step: int | None = None) -> None:
        arr, stale = self._prepare(chunk, obs_step)
        if stale >= arr.shape[0]:
            self.ignored += 1  # entirely in the past: keep what we have
            return
        self._set(arr[stale:])
        self.integrated += 1


class RTCBuffer(NaiveAsyncBuffer):
    """Real-time chunking: the policy is asked with the pending prefix frozen, then we switch.

    The policy's chunk already agrees with the prefix it was given for the first `delay` steps,
    so switching (after dropping the stale head) is continuous without any blending here.
    """

    name = "rtc"
    uses_prefix = True


class SmoothingBuffer(ActionBuffer):
    """χ0 temporal chunk-wise smoothing (DESIGN.md, Algorithm 1).

    `k` counts the actions executed from the current buffer since the last update. On a new chunk:
    d = min(k, d_max) stale actions are dropped (the update is ignored when d ≥ H); an old buffer
    shorter than m_min is padded with its last action (an empty one is the last executed action
    repeated m_min times, as in the reference; with nothing ever executed there is no old part);
    the overlap L = min(|old|, |new_rem|) is cross-faded with wᵢ = 1 − i/max(L−1, 1) (old → new) and
    the rest of the new chunk appended; k is reset.
    """

    name = "smoothing"

    def __init__(self, d_max: int = 8, m_min: int = 8) -> None:
        super().__init__()
        if d_max < 0 or m_min < 0:
            raise ValueError(f"smoothing: d_max and m_min must be >= 0, got d_max={d_max}, m_min={m_min}")
        self.d_max = int(d_max)
        self.m_min = int(m_min)
        self.k = 0

    def params(self) -> dict[str, Any]:
        return {"d_max": self.d_max, "m_min": self.m_min}

    def pop(self) -> np.ndarray | None:
        action = super().pop()
        if action is not None:
            self.k += 1
        return action

    def integrate(self, chunk: Any, *, obs_step: int | None = None) -> None:
        new, _ = self._prepare(chunk, obs_step)
        d = min(self.k, self.d_max)
        if d >= new.shape[0]:
            self.ignored += 1
            return
        rem = new[d:]
        old = self._buf[self._i :]
        n_old = old.shape[0]
        if n_old < self.m_min:
            if n_old:
                old = np.concatenate([old, np.broadcast_to(old[-1], (self.m_min - n_old, old.shape[1]))])
            elif self.last_action is not None and self.m_min:
                old = np.broadcast_to(self.last_action, (self.m_min, rem.shape[1]))
        L = min(old.shape[0], rem.shape[0])
        if L == 0:
            self._set(rem)
        else:
            w = crossfade_weights(L)
            # w·old + (1−w)·new  ==  new + w·(old − new), computed in place
            if rem.shape[0] == L:
                out = old[:L] - rem
                out *= w
                out += rem
            else:
                out = rem.copy()
                head = out[:L]
                np.subtract(old[:L], head, out=head)
                head *= w
                head += rem[:L]
            self._buf = out
            self._i = 0
        self.k = 0
        self.integrated += 1


class SmoothingRTCBuffer(SmoothingBuffer):
    """Smoothing on top of real-time chunking: the policy sees the frozen prefix, then Algorithm 1 merges."""

    name = "smoothing+rtc"
    uses_prefix = True


class TemporalEnsemblingBuffer(ActionBuffer):
    """ACT temporal ensembling: every stored prediction for a tick is averaged, wᵢ = exp(−m·i), oldest first.

    Predictions live in a `[N, H, A]` ring of the last `ceil(H)` chunks with their start ticks; `pop`
    gathers the rows that cover the current tick in one fancy-index and one weighted sum.
    """

    name = "temporal_ensembling"

    def __init__(self, m: float = 0.01, max_chunks: int | None = None) -> None:
        super().__init__()
        self.m = float(m)
        self.max_chunks = max_chunks
        self._chunks: np.ndarray | None = None  # [N, H, A]
        self._starts = np.zeros(0, dtype=np.int64)  # absolute tick of each chunk's row 0, oldest first
        self._cap = max_chunks or 0

    def params(self) -> dict[str, Any]:
        return {"m": self.m, "max_chunks": self.max_chunks}

    def integrate(self, chunk: Any, *, obs_step: int | None = None) -> None:
        arr, _ = self._prepare(chunk, obs_step)
        start = self.t if obs_step is None else int(obs_step)
        H = arr.shape[0]
        if self._chunks is None:
            self._chunks = np.zeros((0, H, arr.shape[1]), dtype=np.float32)
            self._cap = self.max_chunks or H
        if arr.shape[0] != self._chunks.shape[1]:
            raise ValueError(f"temporal_ensembling: chunk length {H} differs from the first chunk's {self._chunks.shape[1]}")
        if start + H <= self.t:
            self.ignored += 1
            return
        keep = self._starts + H > self.t  # chunks that still cover now or later
        chunks = self._chunks[keep]
        starts = self._starts[keep]
        if chunks.shape[0] >= self._cap:
            chunks, starts = chunks[1:], starts[1:]
        self._chunks = np.concatenate([chunks, arr[None]])
        self._starts = np.append(starts, start)
        self.integrated += 1

    def clear(self) -> None:
        if self._chunks is not None:
            self._chunks, self._starts = self._chunks[:0], self._starts[:0]

    def __len__(self) -> int:
        if self._chunks is None or self._starts.size == 0:
            return 0
        return max(0, int(self._starts.max()) + self._chunks.shape[1] - self.t)

    def _rows_for(self, tick: int) -> tuple[np.ndarray, np.ndarray]:
        assert self._chunks is not None
        off = tick - self._starts
        ok = (off >= 0) & (off < self._chunks.shape[1])
        return np.nonzero(ok)[0], off[ok]

    def _ensemble(self, tick: int) -> np.ndarray | None:
        if self._chunks is None or self._starts.size == 0:
            return None
        idx, off = self._rows_for(tick)
        if idx.size == 0:
            return None
        preds = self._chunks[idx, off]  # [n, A], oldest first
        w = np.exp(-self.m * np.arange(idx.size, dtype=np.float32))
        return (w @ preds / w.sum()).astype(np.float32)

    def pending(self) -> np.ndarray:
        out = [a for a in (self._ensemble(self.t + j) for j in range(len(self))) if a is not None]
        return np.stack(out) if out else np.zeros((0, self.action_dim or 0), dtype=np.float32)

    def pop(self) -> np.ndarray | None:
        action = self._ensemble(self.t)
        self.t += 1
        if action is not None:
            self.last_action = action
        return action


def _weighted_average(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    return 0.3 * old + 0.7 * new


def _latest_only(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    return new


def _average(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    return 0.5 * old + 0.5 * new


def _conservative(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    return 0.7 * old + 0.3 * new


AGGREGATE_FNS: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "weighted_average": _weighted_average,
    "latest_only": _latest_only,
    "average": _average,
    "conservative": _conservative,
}
"""LeRobot async-client aggregation of overlapping steps (old, new) -> combined."""


class AggregateBuffer(ActionBuffer):
    """LeRobot's async client: drop executed steps, combine overlapping ones, append the rest.

    A new chunk is requested when the queue holds at most `threshold` × chunk length actions.
    """

    name = "aggregate"

    def __init__(self, fn: str = "weighted_average", threshold: float = 0.5) -> None:
        super().__init__()
        if fn not in AGGREGATE_FNS:
            raise ValueError(f"aggregate: fn must be one of {sorted(AGGREGATE_FNS)}, got {fn!r}")
        self.fn = fn
        self._fn = AGGREGATE_FNS[fn]
        self.threshold = float(threshold)

    def params(self) -> dict[str, Any]:
        return {"fn": self.fn, "threshold": self.threshold}

    def integrate(self, chunk: Any, *, obs_step: int | None = None) -> None:
        arr, stale = self._prepare(chunk, obs_step)
        if stale >= arr.shape[0]:
            self.ignored += 1
            return
        new = arr[stale:]  # new[j] is for tick t + j; the queue's row j is for tick t + j too
        old = self._buf[self._i :]
        L = min(old.shape[0], new.shape[0])
        out = new.copy()
        if L:
            out[:L] = self._fn(old[:L], new[:L])
        self._buf, self._i = out, 0
        self.integrated += 1

    def needs_chunk(self) -> bool:
        if self.chunk_length is None:
            return True
        return len(self) <= self.threshold * self.chunk_length


@dataclass(frozen=True)
class _Spec:
    cls: type[ActionBuffer]
    doc: str


BUFFERS: dict[str, _Spec] = {
    "sync": _Spec(SyncBuffer, "infer, execute the chunk, infer again (the robot waits)"),
    "naive_async": _Spec(NaiveAsyncBuffer, "switch to the newest chunk, dropping its stale head"),
    "temporal_ensembling": _Spec(TemporalEnsemblingBuffer, "ACT: average all predictions, exp(-m i), oldest first"),
    "aggregate": _Spec(AggregateBuffer, "LeRobot async: combine overlapping steps (fn=weighted_average|...)"),
    "smoothing": _Spec(SmoothingBuffer, "χ0 Algorithm 1: drop d=min(k,d_max), pad to m_min, cross-fade"),
    "rtc": _Spec(RTCBuffer, "real-time chunking: frozen prefix passed to the policy, then switch"),
    "smoothing+rtc": _Spec(SmoothingRTCBuffer, "RTC prefix to the policy, then Algorithm 1 smoothing"),
}


def make_buffer(name: str, **params: Any) -> ActionBuffer:
    """Create a buffer by name (`sync`, `naive_async`, `temporal_ensembling`, `aggregate`, `smoothing`,
    `rtc`, `smoothing+rtc`); `aggregate:average` style names select the aggregate function."""
    base, _, variant = name.partition(":")
    if base not in BUFFERS:
        raise ValueError(f"buffer: unknown name {name!r}; expected one of {sorted(BUFFERS)}")
    if variant:
        if base != "aggregate":
            raise ValueError(f"buffer: only 'aggregate' takes a ':variant', got {name!r}")
        params = {"fn": variant, **params}
    try:
        return BUFFERS[base].cls(**params)
    except TypeError as exc:
        raise ValueError(f"buffer {name!r}: bad parameters {params} ({exc})") from None


def smoothing_reference(
    old: list[list[float]],
    k: int,
    new: list[list[float]],
    d_max: int = 8,
    m_min: int = 8,
    last_executed: list[float] | None = None,
) -> tuple[list[list[float]], int]:
    """Algorithm 1 written straight from the paper with Python lists: the oracle and the speed baseline."""
    d = min(k, d_max)
    if d >= len(new):
        return old, k
    new_rem = new[d:]
    old = [list(a) for a in old]
    if len(old) < m_min:
        if old:
            old = old + [list(old[-1]) for _ in range(m_min - len(old))]
        elif last_executed is not None:
            old = [list(last_executed) for _ in range(m_min)]
    L = min(len(old), len(new_rem))
    buf = []
    for i in range(L):
        w = 1 - i / max(L - 1, 1)
        buf.append([w * o + (1 - w) * n for o, n in zip(old[i], new_rem[i])])
    buf.extend(list(a) for a in new_rem[L:])
    return buf, 0
