"""New-user rough edges of the CLI: the README's activation step, a closed pipe, choices and defaults in --help,
and the learning-rate warm-up of short training runs."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from chi0.cli.main import build_parser

REPO = Path(__file__).resolve().parents[2]


def test_readme_activates_the_venv_before_the_first_bare_chi0_command():
    text = (REPO / "README.md").read_text(encoding="utf-8")
    code = "\n".join(re.findall(r"```bash\n(.*?)```", text, flags=re.S))  # the shell blocks a reader copies
    first_bare = re.search(r"^chi0 \w", code, flags=re.M)
    activate = code.find("source .venv/bin/activate")
    assert first_bare is not None and 0 <= activate < first_bare.start()


def test_closed_pipe_ends_quietly(tmp_path):
    from chi0.data import create_dataset

    w = create_dataset(tmp_path / "ds", fps=10, features={"action": {"dtype": "float32", "shape": [2], "names": None}})
    w.add_frame({"action": [0.0, 1.0], "task": "t"})
    w.save_episode()
    w.finalize()
    # `chi0 data info DS | head -0`: the reader is gone before chi0 writes a byte
    proc = subprocess.Popen([sys.executable, "-m", "chi0", "data", "info", str(tmp_path / "ds")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141
    assert "Traceback" not in err and "BrokenPipeError" not in err


def _help(*path: str) -> str:
    parser = build_parser()
    for name in path:
        parser = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._group_actions[0]))
                      ).choices[name]
    return " ".join(parser.format_help().split())


@pytest.mark.parametrize("path, needles", [
    (("eval", "sim"), ["sync | naive_async", "smoothing+rtc", "default: smoothing"]),
    (("model-arithmetic",), ["inverse_loss", "greedy", "or 'all'"]),
    (("advantage", "train"), ["--steps", "(default: 2000)"]),
    (("deploy",), ["--indicator", "{positive,negative,none}", "--cfg-scale"]),
])
def test_help_lists_choices_and_defaults(path, needles):
    text = _help(*path)
    for needle in needles:
        assert needle in text, (path, needle)


def test_short_runs_scale_the_warmup(caplog):
    from chi0.train.fit import effective_warmup, lr_lambda

    assert effective_warmup(100, 3000) == 100 and effective_warmup(100, 200) == 100
    with caplog.at_level("WARNING"):
        assert effective_warmup(100, 50) == 5
    assert "warm-up of 100 steps" in caplog.text
    # with the scaled warm-up a 50-step run reaches the full learning rate
    assert max(lr_lambda(s, warmup=effective_warmup(100, 50), total=50, min_ratio=0.05) for s in range(50)) == 1.0


def test_a_group_whose_optional_dependency_is_missing_is_named_not_offered():
    code = ("import sys; sys.modules['mujoco'] = None\n"  # as in a LeRobot env without MuJoCo
            "from chi0.cli.main import build_parser\n"
            "p = build_parser(); print(p.format_help())\n"
            "print('MERGE_OK' if p.parse_args(['merge', '--candidates', 'a', '--out', 'b']).handler else '')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert "not available in this install: sim (needs mujoco)" in out and "MERGE_OK" in out
