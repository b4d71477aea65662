"""Labelling rules: end-of-episode spans, exact top-ε counts, prompts; pairs stay inside episodes."""

from __future__ import annotations

import numpy as np
import pytest

from chi0.advantage.labeling import advantage_prompt, end_spans, progress_advantage, top_fraction_indicator
from chi0.advantage.pairs import PairDataset, PairSampling, variant_target
from chi0.advantage.table import EpisodeTable


def test_end_spans_shrink_and_rescale() -> None:
    partner, scale = end_spans(10, 4)
    assert partner.tolist() == [4, 5, 6, 7, 8, 9, 9, 9, 9, 9]
    assert scale[:6].tolist() == [1.0] * 6
    assert scale[6:9].tolist() == pytest.approx([4 / 3, 4 / 2, 4 / 1])
    assert scale[9] == 0.0


def test_progress_advantage_is_rescaled_near_the_end() -> None:
    p = np.linspace(0.0, 0.9, 10)  # 0.1 per frame
    a = progress_advantage(p, 4)
    assert a == pytest.approx(np.full(10, 0.4), abs=1e-6)  # the rescale keeps the rate at the end
    assert progress_advantage(p, 4, target_scale=3.0)[0] == pytest.approx(1.0)  # clipped to [-1, 1]


@pytest.mark.parametrize("top", [0.1, 0.3, 0.5, 0.77])
def test_exactly_top_fraction_positive_with_ties(top: float) -> None:
    rng = np.random.default_rng(0)
    values = [np.round(rng.normal(size=n), 1) for n in (37, 80, 13)]  # many ties
    flags = top_fraction_indicator(values, top)
    flat_v, flat_f = np.concatenate(values), np.concatenate(flags)
    assert flat_f.sum() == round(top * flat_v.size)
    assert flat_v[flat_f].min() >= flat_v[~flat_f].max()  # the positives are the largest
    assert [f.shape[0] for f in flags] == [37, 80, 13]


def test_top_fraction_per_stage() -> None:
    rng = np.random.default_rng(1)
    values = [rng.normal(size=60), rng.normal(size=45)]
    stages = [np.repeat([0, 1, 2], 20), np.repeat([0, 1, 2], 15)]
    # stage 2 holds all the large values: a global top-30% would put nearly every positive there
    for v, s in zip(values, stages):
        v[s == 2] += 10
    flags = top_fraction_indicator(values, 0.3, groups=stages)
    flat_f, flat_s, flat_v = np.concatenate(flags), np.concatenate(stages), np.concatenate(values)
    for k in range(3):
        sel = flat_s == k
        assert flat_f[sel].sum() == round(0.3 * sel.sum())
        assert flat_v[sel & flat_f].min() >= flat_v[sel & ~flat_f].max()
    glob = np.concatenate(top_fraction_indicator(values, 0.3))
    assert glob[flat_s != 2].sum() == 0


@pytest.mark.parametrize("top", [0.0, 1.0, -0.2, 1.5])
def test_top_outside_open_interval_is_rejected(top: float) -> None:
    with pytest.raises(ValueError, match=f"--top must lie strictly between 0 and 1, got {top}"):
        top_fraction_indicator([np.zeros(4)], top)


def test_prompt_variants_replace_not_stack() -> None:
    assert advantage_prompt("fold the towel", True) == "fold the towel, Advantage: positive"
    assert advantage_prompt("fold the towel, Advantage: positive", False) == "fold the towel, Advantage: negative"


def _marked_table() -> EpisodeTable:
    """Episodes whose state holds (episode id, frame index) so an item shows where it came from."""
    lengths = [5, 40, 17, 1, 60]
    states = [np.stack([np.full(n, e), np.arange(n)], 1).astype(np.float32) for e, n in enumerate(lengths)]
    stages = [np.minimum(np.arange(n) * 2 // max(n, 1), 1) for n in lengths]
    progress = [(np.arange(n) / n).astype(np.float32) for n in lengths]
    return EpisodeTable(state=states, progress=progress, stage_index=stages, num_stages=2)


@pytest.mark.parametrize("variant", ["stage", "direct", "value"])
def test_pairs_never_cross_episodes_and_use_negative_spans(variant: str) -> None:
    table = _marked_table()
    data = PairDataset(table, variant, length=3000, sampling=PairSampling(max_delta=8, p_any=0.3, seed=3))
    deltas = []
    for i in range(len(data)):
        item = data[i]
        ea, ta = item["obs_a.state"].tolist()
        eb, tb = item["obs_b.state"].tolist()
        assert ea == eb == item["episode"].item()
        assert (ta, tb) == (item["frame_a"].item(), item["frame_b"].item())
        ep = int(ea)
        pa, pb = table.progress[ep][int(ta)], table.progress[ep][int(tb)]
        assert item["target"].item() == pytest.approx(variant_target(variant, pa, pb, 2), abs=1e-6)
        assert item["stage"].item() == pytest.approx(table.stage_index[ep][int(ta)] / 2)
        deltas.append(tb - ta)
    deltas = np.asarray(deltas)
    assert (deltas < 0).mean() > 0.3 and (deltas > 0).mean() > 0.3
    assert np.abs(deltas).max() > 8  # the "any frame" pairs reach beyond max_delta
    again = PairDataset(table, variant, length=3000, sampling=PairSampling(max_delta=8, p_any=0.3, seed=3))
    assert again.draw(17) == data.draw(17)  # reproducible per index


def test_stage_target_is_in_stage_units_and_clipped() -> None:
    assert variant_target("stage", 0.1, 0.2, 4) == pytest.approx(0.4)
    assert variant_target("direct", 0.1, 0.2, 4) == pytest.approx(0.1)
    assert variant_target("stage", 0.0, 0.9, 4) == 1.0
    assert variant_target("stage", 0.9, 0.0, 4) == -1.0
