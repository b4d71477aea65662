"""Every buffer against a hand-computed example, and property tests against the paper's Algorithm 1."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from chi0.deploy import BUFFERS, make_buffer, smoothing_reference


def ramp(start: float, n: int, dim: int = 1) -> np.ndarray:
    return np.repeat(np.arange(start, start + n, dtype=np.float32)[:, None], dim, axis=1)


def drain(buf, n: int) -> list:
    return [buf.pop() for _ in range(n)]


# ---------------------------------------------------------------------------------------------------------
# smoothing: Algorithm 1 worked by hand (d_max=2, m_min=3 so every branch shows in a short example)


def test_smoothing_drop_and_crossfade_by_hand():
    buf = make_buffer("smoothing", d_max=2, m_min=3)
    buf.integrate(ramp(0, 10))  # nothing executed yet: k=0, no old part -> the chunk as is
    assert [float(a[0]) for a in drain(buf, 4)] == [0, 1, 2, 3]
    assert buf.k == 4
    buf.integrate(ramp(10, 10))  # d = min(4, 2) = 2 -> rem = 12..19; old = 4..9 (6 >= m_min), L = 6
    # w = 1 - i/5 = 1, .8, .6, .4, .2, 0 ; w*old + (1-w)*rem
    expected = [4.0, 0.8 * 5 + 0.2 * 13, 0.6 * 6 + 0.4 * 14, 0.4 * 7 + 0.6 * 15, 0.2 * 8 + 0.8 * 16, 17.0, 18.0, 19.0]
    np.testing.assert_allclose(buf.pending()[:, 0], expected, rtol=1e-6)
    assert buf.k == 0 and len(buf) == 8


def test_smoothing_pads_short_old_buffer_by_hand():
    buf = make_buffer("smoothing", d_max=2, m_min=3)
    buf.integrate(ramp(0, 5))
    drain(buf, 4)  # one action (4) left, shorter than m_min=3 -> padded to 4, 4, 4
    buf.integrate(ramp(100, 6))  # d = 2 -> rem = 102..105 ; L = min(3, 4) = 3 ; w = 1, .5, 0
    np.testing.assert_allclose(buf.pending()[:, 0], [4.0, 0.5 * 4 + 0.5 * 103, 104.0, 105.0], rtol=1e-6)


def test_smoothing_empty_buffer_repeats_last_executed_action():
    buf = make_buffer("smoothing", d_max=8, m_min=4)
    buf.integrate(ramp(0, 3))
    assert [float(a[0]) for a in drain(buf, 3)] == [0, 1, 2]
    assert buf.pop() is None  # ran dry: the loop holds
    buf.integrate(ramp(10, 8))  # k = 3 -> d = 3, rem = 13..17 ; old = [2]*4 ; L = 4, w = 1, 2/3, 1/3, 0
    np.testing.assert_allclose(buf.pending()[:, 0], [2.0, 2 / 3 * 2 + 1 / 3 * 14, 1 / 3 * 2 + 2 / 3 * 15, 16.0, 17.0],
                               rtol=1e-6)


def test_smoothing_ignores_chunk_entirely_stale():
    buf = make_buffer("smoothing", d_max=8, m_min=8)
    buf.integrate(ramp(0, 20))
    drain(buf, 10)
    before = buf.pending()
    buf.integrate(ramp(50, 6))  # d = min(10, 8) = 8 >= 6 -> ignored, k kept
    np.testing.assert_array_equal(buf.pending(), before)
    assert buf.k == 10 and buf.ignored == 1


def test_smoothing_suffix_when_old_longer_than_new():
    buf = make_buffer("smoothing", d_max=0, m_min=0)
    buf.integrate(ramp(0, 10))
    buf.integrate(ramp(100, 3))  # d = 0, old 10 long, rem 3 long: L = 3, old's tail beyond L is dropped
    np.testing.assert_allclose(buf.pending()[:, 0], [0.0, 0.5 * 1 + 0.5 * 101, 102.0])


# ---------------------------------------------------------------------------------------------------------
# the baselines, by hand


def test_sync_executes_prefix_then_waits():
    buf = make_buffer("sync", execute=4)
    assert buf.blocking and buf.needs_chunk()
    buf.integrate(ramp(0, 10), obs_step=0)
    assert not buf.needs_chunk()
    assert [None if a is None else float(a[0]) for a in drain(buf, 5)] == [0, 1, 2, 3, None]
    assert buf.needs_chunk()


def test_naive_async_drops_stale_head():
    buf = make_buffer("naive_async")
    buf.integrate(ramp(0, 10), obs_step=0)
    drain(buf, 3)  # t = 3
    buf.integrate(ramp(100, 10), obs_step=1)  # observed at tick 1 -> 2 ticks stale
    np.testing.assert_array_equal(buf.pending()[:, 0], np.arange(102, 110))
    buf.integrate(ramp(200, 2), obs_step=0)  # 3 stale >= 2 long: ignored
    assert buf.ignored == 1 and float(buf.pending()[0, 0]) == 102


def test_rtc_switches_like_naive_and_wants_prefix():
    buf = make_buffer("rtc")
    assert buf.uses_prefix and not make_buffer("naive_async").uses_prefix
    buf.integrate(ramp(0, 6), obs_step=0)
    drain(buf, 2)
    buf.integrate(ramp(10, 6), obs_step=1)
    np.testing.assert_array_equal(buf.pending()[:, 0], [11, 12, 13, 14, 15])


def test_temporal_ensembling_weights_oldest_first():
    buf = make_buffer("temporal_ensembling", m=0.01)
    buf.integrate(ramp(0, 4), obs_step=0)
    assert float(buf.pop()[0]) == 0.0  # tick 0: only chunk 0
    buf.integrate(ramp(100, 4), obs_step=1)
    buf.integrate(ramp(200, 4), obs_step=1)
    # tick 1: predictions 1 (oldest), 100, 200 with weights 1, e^-0.01, e^-0.02
    w = np.exp(-0.01 * np.arange(3))
    assert float(buf.pop()[0]) == pytest.approx(float(w @ [1, 100, 200] / w.sum()), rel=1e-6)
    drain(buf, 2)  # ticks 2, 3
    assert float(buf.pop()[0]) == pytest.approx(float(w[:2] @ [103, 203] / w[:2].sum()), rel=1e-6)  # tick 4
    assert buf.pop() is None  # tick 5: nothing covers it


@pytest.mark.parametrize(
    ("fn", "w_old"), [("weighted_average", 0.3), ("latest_only", 0.0), ("average", 0.5), ("conservative", 0.7)]
)
def test_aggregate_overlap_by_hand(fn, w_old):
    buf = make_buffer(f"aggregate:{fn}")
    buf.integrate(ramp(0, 10), obs_step=0)
    drain(buf, 4)  # queue 4..9 at t = 4
    assert not buf.needs_chunk()  # 6 > 0.5 * 10
    buf.pop()  # 5 left -> at threshold
    assert buf.needs_chunk()
    buf.integrate(ramp(20, 10), obs_step=2)  # 3 stale -> new 23..29 for ticks 5..11 ; queue 5..9
    old, new = np.arange(5, 10), np.arange(23, 28)
    expected = np.concatenate([w_old * old + (1 - w_old) * new, [28, 29]])
    np.testing.assert_allclose(buf.pending()[:, 0], expected, rtol=1e-6)


def test_make_buffer_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown name"):
        make_buffer("nope")
    with pytest.raises(ValueError, match="fn must be one of"):
        make_buffer("aggregate", fn="median")
    with pytest.raises(ValueError, match="bad parameters"):
        make_buffer("smoothing", window=3)
    with pytest.raises(ValueError, match=r"\[H, A\]"):
        make_buffer("smoothing").integrate(np.zeros(5))
    buf = make_buffer("naive_async")
    buf.integrate(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="action dim 2"):
        buf.integrate(np.zeros((4, 3)))
    with pytest.raises(ValueError, match="future"):
        buf.integrate(np.zeros((4, 2)), obs_step=5)


# ---------------------------------------------------------------------------------------------------------
# properties

ops = st.lists(
    st.one_of(
        st.tuples(st.just("pop"), st.integers(0, 12)),
        st.tuples(st.just("chunk"), st.integers(1, 12), st.integers(0, 6), st.integers(0, 2**31 - 1)),
    ),
    min_size=1,
    max_size=25,
)


@settings(max_examples=150, deadline=None)
@given(ops=ops, d_max=st.integers(0, 10), m_min=st.integers(0, 10))
def test_smoothing_matches_pure_python_algorithm_1(ops, d_max, m_min):
    """The vectorised buffer equals Algorithm 1 written with lists, op for op."""
    buf = make_buffer("smoothing", d_max=d_max, m_min=m_min)
    ref: list[list[float]] = []
    k = 0
    last = None
    for op in ops:
        if op[0] == "pop":
            for _ in range(op[1]):
                got = buf.pop()
                if ref:
                    want = ref.pop(0)
                    k += 1
                    last = want
                    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
                else:
                    assert got is None
        else:
            chunk = np.random.default_rng(op[3]).uniform(-3, 3, (op[1], 3)).astype(np.float32)
            buf.integrate(chunk)
            ref, k = smoothing_reference(ref, k, chunk.tolist(), d_max, m_min, last)
        assert len(buf) == len(ref)
        assert buf.k == k


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(sorted(BUFFERS)), ops=ops)
def test_no_buffer_emits_nan_and_lengths_hold(name, ops):
    buf = make_buffer(name)
    H = None
    for op in ops:
        if op[0] == "pop":
            for _ in range(op[1]):
                a = buf.pop()
                assert a is None or (a.shape == (3,) and np.isfinite(a).all())
        else:
            if name == "temporal_ensembling":
                H = H or op[1]
                n = H
            else:
                n = op[1]
            stale = min(op[2], buf.t)
            chunk = np.random.default_rng(op[3]).uniform(-1e3, 1e3, (n, 3)).astype(np.float32)
            before_next = buf.pending()[:1]
            last = buf.last_action
            buf.integrate(chunk, obs_step=buf.t - stale)
            p = buf.pending()
            assert np.isfinite(p).all()
            # every strategy's buffered actions stay inside the convex hull of what it was given
            assert np.all(p <= 1e3 + 1e-2) and np.all(p >= -1e3 - 1e-2)
            if name in ("naive_async", "rtc", "aggregate:latest_only") and stale < n:
                assert len(buf) == n - stale
            if name in ("smoothing", "smoothing+rtc") and buf.ignored == 0:
                # continuity: the first action after an update is the one the old buffer would have given
                # (or, dry, the last executed one) — the cross-fade starts at w0 = 1
                if before_next.shape[0]:
                    np.testing.assert_allclose(p[0], before_next[0], rtol=1e-5, atol=1e-3)
                elif last is not None:
                    np.testing.assert_allclose(p[0], last, rtol=1e-5, atol=1e-3)


def test_crossfade_weights_formula():
    from chi0.deploy import crossfade_weights

    for L in (1, 2, 5, 50):
        w = crossfade_weights(L)[:, 0]
        assert w.shape == (L,) and w[0] == 1.0
        assert all(math.isclose(float(w[i]), 1 - i / max(L - 1, 1), rel_tol=1e-6) for i in range(L))
