"""`chi0` entry point: collects subcommand groups from `chi0.cli.<group>` modules.

Each group module defines `register(subparsers)`; a group whose module is absent is
simply not offered, so `chi0 --help` lists only commands that exist.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from chi0 import __version__
from chi0.utils import setup_logging

# Order is the order `chi0 --help` lists them.
GROUPS = ("env", "data", "sim", "train", "merge", "advantage", "serve", "deploy", "dagger", "eval", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="chi0",
        description="χ0 toolkit: Model Arithmetic, Stage Advantage, Train-Deploy Alignment.",
    )
    parser.add_argument("--version", action="version", version=f"chi0 {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in GROUPS:
        module_name = f"chi0.cli.{name}"
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                continue  # group not built (yet): do not advertise it
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    setup_logging()
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 0 if args.command is None else 2
    try:
        code = handler(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except (ValueError, FileNotFoundError, FileExistsError, KeyError) as exc:
        # Library errors already name the file/key/shape; show them without a traceback.
        print(f"chi0: error: {exc}", file=sys.stderr)
        return 1
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
