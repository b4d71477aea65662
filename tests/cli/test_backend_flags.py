"""`--backend local|ray [--address]` on every command that fans out: the same results, and a silent
Ray address named within 30 s before any work starts."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest

from chi0.cli.main import build_parser, main

FAN_OUT_COMMANDS = (["demo"], ["eval", "sim", "--policy", "p", "--out", "r.jsonl"], ["sim", "collect", "--out", "d"])


def _free_port() -> int:
    with socket.socket() as s:  # a free port with nothing listening
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("argv", FAN_OUT_COMMANDS, ids=lambda a: " ".join(a[:2]))
def test_every_fan_out_command_takes_the_backend_flags(argv: list[str]) -> None:
    args = build_parser().parse_args([*argv, "--backend", "ray", "--address", "10.0.0.1:6379"])
    assert (args.backend, args.address) == ("ray", "10.0.0.1:6379")
    assert build_parser().parse_args(argv).backend == "local"
    with pytest.raises(SystemExit):
        build_parser().parse_args([*argv, "--backend", "slurm"])


@pytest.mark.parametrize("argv", FAN_OUT_COMMANDS[1:], ids=lambda a: " ".join(a[:2]))
def test_a_silent_ray_address_is_named_quickly(capsys, tmp_path: Path, monkeypatch, argv: list[str]) -> None:
    pytest.importorskip("ray")
    monkeypatch.chdir(tmp_path)
    port = _free_port()
    start = time.monotonic()
    code = main([*argv, "--backend", "ray", "--address", f"127.0.0.1:{port}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert err[-1].startswith("chi0: error: ") and f"127.0.0.1:{port}" in err[-1]
    assert time.monotonic() - start < 30
    assert not (tmp_path / "r.jsonl").exists() and not (tmp_path / "d").exists()  # failed before any work


def test_a_stray_address_without_ray_is_refused(capsys, tmp_path: Path) -> None:
    pytest.importorskip("mujoco")
    code = main(["sim", "collect", "--out", str(tmp_path / "d"), "--episodes", "1", "--workers", "2",
                 "--address", "127.0.0.1:1"])
    err = capsys.readouterr().err
    assert code == 1 and "only meaningful with --backend ray" in err
