"""One spelling of perturbations, `--perturb`, on sim collect, eval sim and dagger collect (older spellings still parse)."""

from __future__ import annotations

import pytest

from chi0.cli.main import build_parser
from chi0.cli.perturb import parse_perturb

COMMANDS = {
    "sim collect": ["sim", "collect", "--out", "x"],
    "eval sim": ["eval", "sim", "--policy", "p", "--out", "x"],
    "dagger collect": ["dagger", "collect", "--out", "x"],
}


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_command_takes_the_same_perturb_spelling(name):
    parser = build_parser()
    for spec in ("slip_prob=0.01,slip_steps=5", '{"slip_prob": 0.01, "slip_steps": 5}'):
        args = parser.parse_args([*COMMANDS[name], "--perturb", spec])
        assert parse_perturb(args.perturb) == {"slip_prob": 0.01, "slip_steps": 5}


def test_older_spellings_still_parse():
    parser = build_parser()
    args = parser.parse_args([*COMMANDS["eval sim"], "--perturbations", '{"slip_prob": 0.02}'])
    assert parse_perturb(args.perturb) == {"slip_prob": 0.02}
    args = parser.parse_args([*COMMANDS["dagger collect"], "--slip-prob", "0.03"])
    assert parse_perturb(args.perturb) == {"slip_prob": 0.03}


def test_perturb_file_and_errors(tmp_path):
    (tmp_path / "p.json").write_text('{"action_noise": 0.01}')
    assert parse_perturb(str(tmp_path / "p.json")) == {"action_noise": 0.01}
    with pytest.raises(ValueError, match="NAME=VALUE"):
        parse_perturb("slip_prob")
    with pytest.raises(ValueError, match="expected a number"):
        parse_perturb("slip_prob=lots")
    assert parse_perturb(None) is None
