"""The float64 mix and its hand-made bfloat16 casts give exactly ml_dtypes' bits (issue 28: the orbax merge's time)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

ml_dtypes = pytest.importorskip("ml_dtypes", reason="the optional extra chi0[jax] is not installed")

from chi0.arithmetic import array_mix  # noqa: E402

BF16 = np.dtype(ml_dtypes.bfloat16)


def hard_float64s(rng: np.random.Generator) -> np.ndarray:
    """Values where a double rounding would go wrong, plus the special and out-of-range ones."""
    f32max, bmax = float(np.finfo(np.float32).max), float(ml_dtypes.finfo(BF16).max)
    edge = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, f32max, -f32max, bmax, bmax * (1 + 2**-9), 1e39, -1e39,
                     1e-50, 2.0**-149, 2.0**-150, 2.0**-133, 2.0**-134 * 3, 2.0**-126, 1 + 2**-8, 1 + 2**-8 + 2**-30,
                     1 + 2**-8 - 2**-30, -(1 + 2**-8 + 2**-30), 1 + 3 * 2**-8 - 2**-40])
    nans = np.array([0x7FF0000000000001, 0xFFF0000020000000, 0x7FFFFFFFFFFFFFFF], np.uint64).view(np.float64)
    grid = rng.standard_normal(50_000).astype(np.float32).astype(BF16).astype(np.float64)
    half_ulp = np.abs(grid) * 2.0**-8 * rng.choice([-1, 1], grid.size)
    ties = grid + half_ulp * (1 + rng.choice([0, 2.0**-20, -2.0**-20, 2.0**-30, -2.0**-45], grid.size))
    bits = rng.integers(0, 2**64, 50_000, dtype=np.uint64).view(np.float64)
    scaled = rng.standard_normal(50_000) * 10.0 ** rng.integers(-45, 40, 50_000)
    return np.concatenate([edge, nans, ties, bits, scaled])


def test_cast_to_bfloat16_is_ml_dtypes_bit_for_bit():
    src = hard_float64s(np.random.default_rng(0))
    out = np.empty(src.size, BF16)
    with np.errstate(over="ignore", invalid="ignore"):
        want = src.astype(BF16)
    array_mix.cast_to_bfloat16(src, out, array_mix._Buffers(src.size))
    np.testing.assert_array_equal(out.view(np.uint16), want.view(np.uint16))


@pytest.mark.parametrize("alpha", [[0.25] * 4, [0.3, 0.2, 0.4, 0.1], [0.0, 1.0, 0.0, 0.0], [1 / 3, 1 / 3, 1 / 3, 0.0]])
def test_mix_equals_the_float64_formula_in_every_dtype_and_any_cut(alpha):
    rng = np.random.default_rng(1)
    n = 3 * array_mix.BLOCK_ELEMENTS + 17  # several blocks and a ragged end
    parts = [rng.standard_normal(n).astype(np.float32).astype(BF16) for _ in range(4)]
    parts[0][:4] = np.array([np.nan, np.inf, -np.inf, -0.0], np.float32).astype(BF16)
    for dtype in (BF16, np.dtype(np.float32), np.dtype(np.float16)):
        xs = [p.astype(dtype) for p in parts]
        used = [(x, a) for x, a in zip(xs, alpha) if a != 0.0]  # a zero weight takes no part (not even NaN·0)
        with np.errstate(invalid="ignore"):
            want = used[0][0].astype(np.float64) * used[0][1]
            for x, a in used[1:]:
                want = want + x.astype(np.float64) * a
            want = want.astype(dtype)
        with ThreadPoolExecutor(3) as pool:
            for got in (array_mix.mix_arrays(xs, alpha, dtype), array_mix.mix_arrays(xs, alpha, dtype, pool=pool, pieces=3)):
                assert got.dtype == dtype
                np.testing.assert_array_equal(got.view(f"u{dtype.itemsize}"), want.view(f"u{dtype.itemsize}"))
