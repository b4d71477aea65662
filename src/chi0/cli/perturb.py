"""`--perturb`: the one spelling of simulator perturbations on every command (sim collect, eval sim,
dagger collect). Accepts `NAME=VALUE,...` (e.g. `slip_prob=0.01,action_noise=0.01`), a JSON object, or a
path to a JSON file holding one; field names are `chi0.sim.perturb.Perturbations`' (docs/sim.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

HELP = ("simulator perturbations: NAME=VALUE,... (e.g. slip_prob=0.01,action_noise=0.01), a JSON object or a "
        "JSON file (fields: docs/sim.md)")


def parse_perturb(text: str | None) -> dict[str, Any] | None:
    """The perturbation fields of a `--perturb` value (None when not given)."""
    if not text:
        return None
    stripped = text.strip()
    if stripped.startswith("{") or stripped.endswith(".json"):
        try:
            data = json.loads(stripped) if stripped.startswith("{") else json.loads(Path(stripped).read_text())
        except FileNotFoundError:
            raise ValueError(f"--perturb: {stripped}: file not found") from None
        except json.JSONDecodeError as exc:
            raise ValueError(f"--perturb: not valid JSON ({exc})") from None
        if not isinstance(data, dict):
            raise ValueError(f"--perturb: expected a JSON object of perturbation fields, got {text!r}")
        return data
    out: dict[str, Any] = {}
    for item in stripped.split(","):
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise ValueError(f"--perturb: {item!r} is not NAME=VALUE")
        try:
            out[name.strip()] = json.loads(value)
        except json.JSONDecodeError:
            raise ValueError(f"--perturb: {name.strip()}={value!r}: expected a number") from None
    return out


def add_perturb(parser: argparse.ArgumentParser, *aliases: str) -> None:
    """Add `--perturb` (and hidden older spellings `aliases`, which still work)."""
    parser.add_argument("--perturb", default=None, metavar="SPEC", help=HELP)
    for alias in aliases:
        parser.add_argument(alias, dest="perturb", default=None, help=argparse.SUPPRESS)
