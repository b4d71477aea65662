"""The installed `chi0` console script works in a fresh process and reports facts truthfully."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import torch

import chi0

REPO = Path(__file__).resolve().parents[2]


def _chi0_exe() -> str:
    exe = Path(sys.executable).with_name("chi0")
    if exe.exists():
        return str(exe)
    found = shutil.which("chi0")
    assert found, "chi0 console script is not installed"
    return found


def test_env_json_reports_installed_torch() -> None:
    proc = subprocess.run([_chi0_exe(), "env", "--json"], capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr
    facts = json.loads(proc.stdout)
    assert facts["torch"] == torch.__version__
    assert facts["torch_threads"] >= 1
    assert facts["chi0"] == chi0.__version__
    assert facts["python"] == ".".join(map(str, sys.version_info[:3]))
    assert facts["gl_backend"] in (None, "egl", "osmesa")


def test_version_and_help_list_only_registered_groups() -> None:
    proc = subprocess.run([_chi0_exe(), "--version"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0 and chi0.__version__ in proc.stdout
    from chi0.cli.main import GROUPS, build_parser

    help_text = build_parser().format_help()
    for group in GROUPS:
        module = REPO / "src" / "chi0" / "cli" / f"{group}.py"
        listed = re.search(rf"^\s+{re.escape(group)}\s", help_text, re.MULTILINE) is not None
        assert listed == module.exists(), f"group {group!r}: listed={listed}, module exists={module.exists()}"


def test_library_errors_are_one_line_without_traceback(tmp_path: Path, capsys) -> None:
    from chi0.cli.main import main

    def boom(_args):
        raise FileNotFoundError(f"{tmp_path}/meta/info.json: file not found")

    import argparse

    from chi0.cli import main as main_mod

    original = main_mod.build_parser

    def parser_with_boom() -> argparse.ArgumentParser:
        parser = original()
        sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
        sub.add_parser("boom").set_defaults(handler=boom)
        return parser

    main_mod.build_parser = parser_with_boom
    try:
        assert main(["boom"]) == 1
    finally:
        main_mod.build_parser = original
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"chi0: error: {tmp_path}/meta/info.json: file not found"]


def test_ci_runs_the_readme_test_command() -> None:
    ci = (REPO / ".ci" / "run").read_text()
    commands = [ln.strip() for ln in ci.splitlines() if ln.strip() and not ln.startswith(("#", "set ", "cd "))]
    readme = (REPO / "README.md").read_text()
    first_screen = "\n".join(readme.splitlines()[:40])
    assert commands == ["make test"]
    assert "make test" in first_screen and "make demo" in first_screen
