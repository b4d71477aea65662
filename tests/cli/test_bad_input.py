"""Issue 17 §4: bad command-line input gets one clear line (exit 1/2), never a traceback, and absurd
values are refused before any work starts."""

from __future__ import annotations

import pytest

from chi0.cli.main import main


def run(capsys, *argv: str) -> tuple[int, str]:
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse refusals
        code = int(exc.code or 0)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err.strip().splitlines()[-1] if err.strip() else ""


@pytest.mark.parametrize("argv, flag", [
    (["train", "--dataset", "d", "--out", "o", "--lr", "nan"], "--lr"),
    (["train", "--dataset", "d", "--out", "o", "--lr", "inf"], "--lr"),
    (["train", "--dataset", "d", "--out", "o", "--lr", "0"], "--lr"),
    (["train", "--dataset", "d", "--out", "o", "--lr", "-1e-4"], "--lr"),
    (["train", "--dataset", "d", "--out", "o", "--steps", "0"], "--steps"),
    (["sim", "collect", "--task", "transfer_cube", "--out", "o", "--image-size", "0x0"], "--image-size"),
    (["sim", "collect", "--task", "transfer_cube", "--out", "o", "--episodes", "0"], "--episodes"),
    (["merge", "--candidates", "a", "b", "--out", "o", "--workers", "0"], "--workers"),
    (["merge", "--candidates", "a", "b", "--out", "o", "--workers", "-3"], "--workers"),
    (["merge", "--candidates", "a", "b", "--out", "o", "--max-shard-size", "0"], "--max-shard-size"),
    (["deploy", "--policy", "p", "--steps", "-1"], "--steps"),
    (["deploy", "--policy", "p", "--episodes", "0"], "--episodes"),
    (["deploy", "--policy", "p", "--rate", "-50"], "--rate"),
    (["deploy", "--policy", "p", "--max-delta", "-1"], "--max-delta"),
    (["deploy", "--policy", "p", "--latency", "-2"], "--latency"),
    (["serve", "--policy", "p", "--port", "70000"], "--port"),
    (["serve", "--policy", "p", "--port", "-1"], "--port"),
])
def test_absurd_values_are_refused_in_one_line(capsys, argv, flag):
    code, line = run(capsys, *argv)
    assert code == 2 and f"argument {flag}" in line, line


def test_info_json_holding_a_list_is_one_line(capsys, tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text("[1, 2]")
    code, line = run(capsys, "data", "info", str(tmp_path))
    assert code == 1 and "info.json" in line and "JSON object" in line, line


def test_merge_refuses_an_output_that_is_or_contains_an_input(capsys, tmp_path):
    a, b = tmp_path / "cands" / "a", tmp_path / "cands" / "b"
    for c in (a, b):
        c.mkdir(parents=True)
        (c / "model.safetensors").write_bytes(b"precious")
    for out in (a, tmp_path / "cands"):
        code, line = run(capsys, "merge", "--candidates", str(a), str(b), "--out", str(out), "--overwrite")
        assert code == 1 and "input" in line and str(out) in line, line
    assert (a / "model.safetensors").read_bytes() == b"precious"


@pytest.mark.parametrize("kw", [
    {"max_delta": -1.0}, {"max_delta": 0.0}, {"max_delta": float("nan")}, {"max_delta": [0.1, -0.1]},
    {"lower": [-1, float("nan")], "upper": [1, 1]}, {"lower": [-1, -1, -1], "upper": [1, 1, 1], "action_dim": 2},
    {"lower": [1, 1], "upper": [-1, -1]},
])
def test_safety_layer_refuses_configs_that_cannot_be_safe(kw):
    from chi0.deploy import SafetyConfig, SafetyLayer

    with pytest.raises(ValueError, match="safety"):
        SafetyLayer(SafetyConfig(**kw))
