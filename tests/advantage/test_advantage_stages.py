"""Stage annotation: the progress formula and the boundaries files people write by hand."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from chi0.advantage.stages import episode_stage_columns, read_boundaries


def test_progress_matches_formula_frame_by_frame() -> None:
    length, bounds, s = 10, [3, 7], 3  # stages: [0,3) [3,7) [7,10)
    cols = episode_stage_columns(length, bounds, s)
    starts, ends = [0, 3, 7], [3, 7, 10]
    for t in range(length):
        k = sum(t >= b for b in bounds)
        expected = k / s + (1 / s) * (t - starts[k]) / (ends[k] - starts[k])
        assert cols["stage_index"][t] == k
        assert cols["stage_progress_gt"][t] == pytest.approx(expected, abs=1e-6)
        assert cols["progress_gt"][t] == pytest.approx(t / (length - 1), abs=1e-6)
    assert cols["stage_index"].dtype == np.int64 and cols["stage_progress_gt"].dtype == np.float32


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def test_csv_wide_and_long_and_json_forms_agree(tmp_path: Path) -> None:
    lengths = [20, 30]
    wide = _write(tmp_path / "b.csv", "episode_index,b1,b2\n0,5,12\n1,10,20\n")
    long = _write(tmp_path / "l.csv", "episode_index,stage_index,start,end\n0,0,0,5\n0,1,5,12\n0,2,12,20\n"
                                      "1,0,0,10\n1,2,20,30\n1,1,10,20\n")
    js = _write(tmp_path / "b.json", json.dumps({"num_stages": 3, "unit": "frames",
                                                 "episodes": {"0": [5, 12], "1": [10, 20]}}))
    js_list = _write(tmp_path / "c.json", json.dumps([{"episode_index": 0, "boundaries": [5, 12]},
                                                      {"episode_index": 1, "boundaries": [10, 20]}]))
    for f in (wide, long, js, js_list):
        sb = read_boundaries(f, episode_lengths=lengths, fps=10)
        assert sb.num_stages == 3, f
        assert sb.episodes == {0: [5, 12], 1: [10, 20]}, f


def test_seconds_are_converted_with_fps(tmp_path: Path) -> None:
    f = _write(tmp_path / "s.json", json.dumps({"unit": "seconds", "episodes": {"0": [0.5, 1.25]}}))
    sb = read_boundaries(f, episode_lengths=[40], fps=20)
    assert sb.episodes[0] == [10, 25]
    g = _write(tmp_path / "s.csv", "episode_index,b1\n0,1.5\n")
    assert read_boundaries(g, episode_lengths=[40], fps=20, unit="seconds").episodes[0] == [30]


@pytest.mark.parametrize(("text", "match"), [
    ("episode_index,b1,b2\n0,5,25\n", r"episode 0: boundary 25 is outside the episode"),
    ("episode_index,b1,b2\n0,12,5\n", r"episode 0: boundaries must increase, but 5 follows 12"),
    ("episode_index,b1,b2\n0,0,5\n", r"episode 0: boundary 0 is outside"),
    ("episode_index,b1,b2\n0,5,5\n", r"must increase"),
    ("episode_index,b1\n0,2.5\n", r"episode 0: boundary '2.5' is not a whole frame"),
    ("episode_index,b1\n7,5\n", r"episode 7 does not exist"),
    ("episode_index,b1\n0,x\n", r"episode 0: boundary 'x' is not a number"),
    ("ep,b1\n0,5\n", r"'episode_index' column"),
])
def test_bad_boundaries_name_the_episode_and_value(tmp_path: Path, text: str, match: str) -> None:
    f = _write(tmp_path / "bad.csv", text)
    with pytest.raises(ValueError, match=match):
        read_boundaries(f, episode_lengths=[20], fps=10)


def test_wrong_number_of_stages_and_missing_episodes(tmp_path: Path) -> None:
    f = _write(tmp_path / "b.csv", "episode_index,b1\n0,5\n1,6\n")
    with pytest.raises(ValueError, match=r"episode 0: expected 2 boundaries for 3 stages, got 1"):
        read_boundaries(f, episode_lengths=[20, 20], fps=10, num_stages=3)
    with pytest.raises(ValueError, match=r"episodes \[2\] have no boundaries"):
        read_boundaries(f, episode_lengths=[20, 20, 20], fps=10)
    g = _write(tmp_path / "g.json", json.dumps({"num_stages": 4, "episodes": {"0": [5]}}))
    with pytest.raises(ValueError, match="num_stages=4 but 2"):
        read_boundaries(g, episode_lengths=[20], fps=10, num_stages=2)
    with pytest.raises(FileNotFoundError, match="nope.csv"):
        read_boundaries(tmp_path / "nope.csv", episode_lengths=[20], fps=10)
