"""Normalisation statistics of a merged policy: the statistics of the α-mixture of the candidates' data.

A merged policy θ = Σ αᵢ θᵢ behaves like a policy trained on a mixture of the candidates' training
distributions with weights α, so its normalisation statistics are that mixture's statistics, not the
element-wise average of each number:

- `mean` — Σ αᵢ μᵢ (the mixture's first moment);
- `std` — √(Σ αᵢ (σᵢ² + μᵢ²) − μ²) (the mixture's second central moment);
- `min` / `max` — the smallest / largest over the candidates with αᵢ > 0 (the mixture's support);
- `count` — Σ αᵢ nᵢ (rounded for integer tensors): the weight each candidate's data carries;
- quantiles `qNN` (q01, q10, q50, q90, q99 as LeRobot and openpi store them) — the quantile of the mixture
  CDF F(x) = Σ αᵢ Fᵢ(x), where each Fᵢ is the piecewise-linear CDF through that candidate's stored quantiles
  (and its min at 0 and max at 1 when they are stored; beyond its outermost points it is extended with the
  slope of the nearest segment and clipped to [0, 1]). Inverted per element by bisection to 1e-12 relative;
- any other statistic — Σ αᵢ sᵢ.

Two exact cases: a one-hot α returns that candidate's tensors bit for bit, and a statistic that is
identical in every candidate is returned unchanged (a std only when the means are identical too). Arithmetic is float64; results are cast back to each
tensor's dtype. This module knows the three layouts users bring (see `mix_stats_file`, `mix_norm_stats_json`):
chi0 `stats.safetensors` (`<feature>/<stat>`), LeRobot processor state files (`<feature>.<stat>`) and
openpi `assets/<asset_id>/norm_stats.json` (`{"norm_stats": {feature: {stat: [...]}}}`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chi0.utils import write_json

STAT_RE = re.compile(r"^(mean|std|min|max|count|q\d{2,3})$")
QUANTILE_RE = re.compile(r"^q(\d{2,3})$")
NORM_STATS_NAME = "norm_stats.json"


def split_stat_key(key: str) -> tuple[str, str]:
    """`(feature group, stat)` of a flat statistics key: `action/mean` (chi0), `action.mean` (LeRobot),
    `@stats/<file>/observation.state.q01` (a state key). Unknown stats give `(key, "")`: mixed linearly."""
    head, sep, tail = key.rpartition("/")
    if STAT_RE.match(tail):
        return head, tail
    feature, dot, stat = tail.rpartition(".")
    if dot and STAT_RE.match(stat):
        return head + sep + feature, stat
    return key, ""


def quantile_level(stat: str) -> float | None:
    """`q01` → 0.01, `q50` → 0.5, `q999` → 0.999; None for other stats."""
    m = QUANTILE_RE.match(stat)
    if not m:
        return None
    digits = m.group(1)
    return int(digits) / 10 ** len(digits)


def _mixture_quantile(level: float, points: Sequence[tuple[np.ndarray, np.ndarray]], alpha: np.ndarray
                      ) -> np.ndarray:
    """Per-element quantile `level` of Σ αᵢ Fᵢ, Fᵢ piecewise linear through `points[i] = (xs[k, ...], ps[k])`."""
    shape = points[0][0].shape[1:]
    xs_all = [x.reshape(len(x), -1) for x, _ in points]  # [K_i, E]
    lo = np.min([x.min(0) for x in xs_all], axis=0)
    hi = np.max([x.max(0) for x in xs_all], axis=0)
    span = np.maximum(hi - lo, 1e-12 * np.maximum(np.abs(lo), 1.0))
    lo, hi = lo - span, hi + span  # room for the extended tails

    def cdf(x: np.ndarray) -> np.ndarray:
        total = np.zeros_like(x)
        for a, xs, (_, ps) in zip(alpha, xs_all, points):
            total += a * _piecewise_cdf(x, xs, ps)
        return total

    for _ in range(200):
        mid = 0.5 * (lo + hi)
        below = cdf(mid) < level
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
        if np.all(hi - lo <= 1e-12 * np.maximum(np.abs(hi), 1.0)):
            break
    return (0.5 * (lo + hi)).reshape(shape)


def _piecewise_cdf(x: np.ndarray, xs: np.ndarray, ps: np.ndarray) -> np.ndarray:
    """F(x) per element for knots xs [K, E] (sorted per element) at levels ps [K], linearly extended, clipped."""
    k = xs.shape[0]
    if k == 1:
        return np.where(x < xs[0], 0.0, 1.0)
    # segment index per element: number of knots ≤ x, clamped to a valid segment [0, K-2]
    idx = np.clip((xs <= x[None]).sum(0) - 1, 0, k - 2)
    cols = np.arange(xs.shape[1])
    x0, x1 = xs[idx, cols], xs[idx + 1, cols]
    p0, p1 = ps[idx], ps[idx + 1]
    width = x1 - x0
    frac = np.where(width > 0, (x - x0) / np.where(width > 0, width, 1.0), (x >= x1).astype(np.float64))
    return np.clip(p0 + frac * (p1 - p0), 0.0, 1.0)


def _cdf_points(group: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Knots (values [K, ...], levels [K]) of one candidate's CDF from its quantiles and min/max."""
    pts = [(quantile_level(s), v) for s, v in group.items() if quantile_level(s) is not None]
    if "min" in group:
        pts.append((0.0, group["min"]))
    if "max" in group:
        pts.append((1.0, group["max"]))
    pts.sort(key=lambda p: p[0])
    levels = np.array([p for p, _ in pts], dtype=np.float64)
    values = np.stack([np.asarray(v, dtype=np.float64) for _, v in pts])
    return np.sort(values, axis=0), levels  # sorting guards against rounding-level inversions


def mix_stat_group(groups: Sequence[Mapping[str, np.ndarray]], alpha: Sequence[float]) -> dict[str, np.ndarray]:
    """The mixture's statistics of one feature: `groups[i]` = candidate i's `{stat: array}` (float64 out)."""
    a = np.asarray(alpha, dtype=np.float64)
    used = [i for i, w in enumerate(a) if w != 0.0]
    if not used:
        raise ValueError("statistics: every weight is zero")
    stats = list(groups[0])
    for i in used:
        if set(groups[i]) != set(stats):
            raise ValueError(f"statistics: candidates store different stats ({sorted(groups[0])} vs "
                             f"{sorted(groups[i])})")
    gs = [{s: np.asarray(groups[i][s], dtype=np.float64) for s in stats} for i in used]
    w = a[used] / a[used].sum()
    out: dict[str, np.ndarray] = {}
    mean = sum(wi * g["mean"] for wi, g in zip(w, gs)) if "mean" in stats else None
    points = None
    for s in stats:
        vals = [g[s] for g in gs]
        same = len(vals) == 1 or all(np.array_equal(vals[0], v) for v in vals[1:])
        if same and s == "std" and "mean" in stats:  # equal spreads around different means still widen
            same = all(np.array_equal(gs[0]["mean"], g["mean"]) for g in gs[1:])
        if same:
            out[s] = vals[0]
        elif s == "mean":
            out[s] = mean
        elif s == "std":
            second = sum(wi * (g["std"] ** 2 + (g["mean"] ** 2 if mean is not None else 0.0))
                         for wi, g in zip(w, gs))
            out[s] = np.sqrt(np.maximum(second - (mean ** 2 if mean is not None else 0.0), 0.0))
        elif s == "min":
            out[s] = np.min(vals, axis=0)
        elif s == "max":
            out[s] = np.max(vals, axis=0)
        elif quantile_level(s) is not None:
            if points is None:
                points = [_cdf_points(g) for g in gs]
            out[s] = _mixture_quantile(quantile_level(s), points, w)
        else:  # count and anything else
            out[s] = sum(wi * v for wi, v in zip(w, vals))
    return out


def mix_flat_stats(states: Sequence[Mapping[str, torch.Tensor]], alpha: Sequence[float]) -> dict[str, torch.Tensor]:
    """Mix flat `{key: tensor}` statistics (any of the key layouts of `split_stat_key`), each tensor cast
    back to its dtype. A one-hot α returns that candidate's tensors themselves."""
    a = [float(x) for x in alpha]
    nonzero = [i for i, w in enumerate(a) if w != 0.0]
    if len(nonzero) == 1:
        return dict(states[nonzero[0]])
    ref = states[0]
    by_group: dict[str, list[str]] = {}
    for key in ref:
        group, stat = split_stat_key(key)
        by_group.setdefault(group if stat else key, []).append(key)
    out: dict[str, torch.Tensor] = {}
    for keys in by_group.values():
        names = [split_stat_key(k)[1] or "value" for k in keys]
        groups = [{n: s[k].detach().to(torch.float64).numpy() for n, k in zip(names, keys)} for s in states]
        mixed = mix_stat_group(groups, a)
        for n, k in zip(names, keys):
            t = ref[k]
            value = torch.from_numpy(np.ascontiguousarray(mixed[n]))
            if not t.is_floating_point():
                value = value.round()
            out[k] = value.to(t.dtype).reshape(t.shape)
    return {k: out[k] for k in ref}


def mix_stats_file(paths: Sequence[Path], alpha: Sequence[float], out: Path) -> int:
    """Mix one statistics safetensors file across candidates into `out`; returns the number of tensors."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    states, metadata = [], None
    for p in paths:
        with safe_open(str(p), framework="pt") as f:
            states.append({k: f.get_tensor(k) for k in f.keys()})  # noqa: SIM118 (safe_open has no __iter__)
            metadata = metadata if metadata is not None else f.metadata()
    ref = states[0]
    for p, s in zip(paths[1:], states[1:]):
        if set(s) != set(ref):
            k = sorted(set(s) ^ set(ref))[0]
            raise ValueError(f"statistics {out.name}: tensor {k!r} is in one of {paths[0]}, {p} but not the other")
        for k, t in ref.items():
            if s[k].shape != t.shape:
                raise ValueError(f"statistics {out.name}: tensor {k!r} has shape {list(t.shape)} in {paths[0]} "
                                 f"but {list(s[k].shape)} in {p}")
    mixed = mix_flat_stats(states, alpha)
    save_file({k: v.contiguous() for k, v in mixed.items()}, str(out), metadata=metadata)
    return len(mixed)


def read_norm_stats(path: Path) -> dict:
    """The `norm_stats` object of an openpi `norm_stats.json` (`{feature: {stat: list}}`), checked."""
    try:
        doc = json.loads(Path(path).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("norm_stats"), dict):
        raise ValueError(f"{path}: expected an object with a 'norm_stats' field")
    return doc["norm_stats"]


def mix_norm_stats(docs: Sequence[Mapping[str, Mapping[str, Any]]], alpha: Sequence[float],
                   names: Sequence[str | Path] | None = None) -> dict[str, dict[str, np.ndarray | None]]:
    """The α-mixture of openpi `norm_stats` objects already read (`names` label them in errors); float64
    arrays out (None where a stat is null)."""
    names = [str(n) for n in names] if names is not None else [f"candidate {i}" for i in range(len(docs))]
    ref = docs[0]
    mixed: dict[str, dict[str, np.ndarray | None]] = {}
    for feature, stats in ref.items():
        groups = []
        for p, d in zip(names, docs):
            if feature not in d:
                raise ValueError(f"{p}: norm_stats has no feature {feature!r} (in {names[0]})")
            g = {s: np.asarray(v, dtype=np.float64) for s, v in d[feature].items() if v is not None}
            for s, v in g.items():
                if s not in stats or stats[s] is None:
                    raise ValueError(f"{p}: norm_stats[{feature!r}] has stat {s!r} that {names[0]} lacks")
                if v.shape != np.asarray(stats[s]).shape:
                    raise ValueError(f"{p}: norm_stats[{feature!r}][{s!r}] has shape {list(v.shape)}, "
                                     f"{names[0]} has {list(np.asarray(stats[s]).shape)}")
            groups.append(g)
        out = mix_stat_group(groups, alpha)
        mixed[feature] = {s: out.get(s) for s in stats}
    return mixed


def mix_norm_stats_json(paths: Sequence[Path], alpha: Sequence[float]) -> dict:
    """openpi `norm_stats.json` of the mixture: `{"norm_stats": {feature: {stat: list}}}`."""
    mixed = mix_norm_stats([read_norm_stats(p) for p in paths], alpha, paths)
    return {"norm_stats": {f: {s: (None if v is None else v.tolist()) for s, v in st.items()}
                           for f, st in mixed.items()}}


def mix_assets(roots: Sequence[Path], alpha: Sequence[float], target: Path) -> list[str]:
    """Rewrite every `target/assets/<asset_id>/norm_stats.json` (copied from the first candidate) as the
    α-mixture of the candidates' files; returns the relative paths rewritten."""
    written = []
    assets = target / "assets"
    if not assets.is_dir():
        return written
    for path in sorted(assets.rglob(NORM_STATS_NAME)):
        rel = path.relative_to(target)
        sources = [Path(r) / rel for r in roots]
        missing = [str(s) for s in sources if not s.is_file()]
        if missing:
            raise FileNotFoundError(f"{missing[0]}: not found (the first candidate has {rel}; norm stats are "
                                    "mixed across candidates)")
        write_json(path, mix_norm_stats_json(sources, alpha))
        written.append(str(rel))
    return written
