"""`chi0 env`: the facts needed to debug an install."""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import sys
from typing import Any

from chi0 import __version__
from chi0.utils.gl import CANDIDATES, probe_backend

OPTIONAL = {
    "gym_aloha": "sim (gym-aloha MuJoCo benchmark)",
    "mujoco": "sim (MuJoCo physics)",
    "openpi_client": "openpi client interoperability",
    "lerobot": "LeRobot adapters",
    "hypothesis": "property tests",
}


def collect_env() -> dict[str, Any]:
    facts: dict[str, Any] = {
        "chi0": __version__,
        "python": platform.python_version(),
        "executable": sys.executable,
        "platform": platform.platform(),
    }
    try:
        import torch

        facts["torch"] = torch.__version__
        facts["torch_threads"] = torch.get_num_threads()
        facts["cuda_available"] = bool(torch.cuda.is_available())
        facts["cuda_devices"] = torch.cuda.device_count() if torch.cuda.is_available() else 0
    except ImportError as exc:
        facts["torch"] = None
        facts["torch_error"] = str(exc)
    for mod in ("numpy", "pyarrow", "av", "safetensors", "accelerate", "msgpack", "websockets"):
        try:
            facts[mod] = importlib.import_module(mod).__version__
        except Exception as exc:  # a broken install is exactly what this command reports
            facts[mod] = f"unavailable ({exc})"
    facts["optional"] = {name: importlib.util.find_spec(name) is not None for name in OPTIONAL}
    if facts["optional"]["mujoco"]:
        try:
            import mujoco

            facts["mujoco"] = mujoco.__version__
        except Exception as exc:
            facts["mujoco"] = f"import failed ({exc})"
        probes = {b: probe_backend(b) for b in CANDIDATES}
        facts["gl_backends"] = {b: {"works": ok, "detail": d} for b, (ok, d) in probes.items()}
        facts["gl_backend"] = next((b for b, (ok, _) in probes.items() if ok), None)
    else:
        facts["mujoco"] = None
        facts["gl_backend"] = None
    return facts


def _run(args: argparse.Namespace) -> int:
    facts = collect_env()
    if args.json:
        print(json.dumps(facts, indent=2))
        return 0
    for key, value in facts.items():
        if key == "optional":
            for name, present in value.items():
                print(f"  optional {name:14s} {'yes' if present else 'no ':3s}  {OPTIONAL[name]}")
        elif key == "gl_backends":
            for b, info in value.items():
                print(f"  gl {b:8s} {'works' if info['works'] else 'fails: ' + info['detail']}")
        else:
            print(f"{key:16s} {value}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("env", help="print Python/torch/MuJoCo/GL facts for debugging an install")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.set_defaults(handler=_run)
