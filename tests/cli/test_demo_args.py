"""`chi0 demo` / `chi0 eval sim` bad input: one-line errors, before any work starts."""

from __future__ import annotations

import socket
import time

import pytest

from chi0.cli.main import main


def _error(capsys, argv: list[str]) -> str:
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code == 1, err
    assert len(err.splitlines()) == 1, err
    assert err.startswith("chi0: error: ")
    return err


@pytest.mark.parametrize(("argv", "needle"), [
    (["demo", "--trials", "0"], "trials=0"),
    (["demo", "--quick", "--trials", "0"], "trials=0"),
    (["demo", "--seeds", "0,1,1"], "duplicate seed(s) [1]"),
    (["demo", "--seeds", "0,x"], "--seeds '0,x'"),
    (["demo", "--profile", "huge"], "--profile 'huge': unknown profile; expected one of default, quick, paper"),
    (["demo", "--operators", "better:0.5,sloppy:0.5"], "sloppy"),
    (["eval", "sim", "--policy", "p", "--out", "r.jsonl", "--trials", "0"], "trials"),
])
def test_bad_input_is_one_line(capsys, tmp_path, monkeypatch, argv: list[str], needle: str) -> None:
    monkeypatch.chdir(tmp_path)
    assert needle in _error(capsys, argv)
    assert not (tmp_path / "runs").exists()  # nothing started


def test_unreachable_ray_address_is_named_quickly(capsys, tmp_path) -> None:
    pytest.importorskip("ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    err = _error(capsys, ["demo", "--quick", "--out", str(tmp_path / "d"), "--backend", "ray",
                          "--address", f"127.0.0.1:{port}"])
    assert f"127.0.0.1:{port}" in err
    assert time.monotonic() - start < 30
    assert not (tmp_path / "d").exists()  # failed before any work
