"""`chi0` entry point: collects subcommand groups from `chi0.cli.<group>` modules.

Each group module defines `register(subparsers)`; a group whose module (or an optional
third-party dependency of it, e.g. mujoco for `sim`) is absent is simply not offered, so
`chi0 --help` lists only commands that work in this install.
"""

from __future__ import annotations

import argparse
import importlib
import os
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
    missing: list[str] = []
    for name in GROUPS:
        module_name = f"chi0.cli.{name}"
        before = (dict(sub._name_parser_map), list(sub._choices_actions))
        try:
            importlib.import_module(module_name).register(sub)
        except ModuleNotFoundError as exc:
            if exc.name != module_name and not (exc.name and not exc.name.startswith("chi0")):
                raise
            # group not built (yet), or its optional dependency (e.g. mujoco for `sim`) is not
            # installed here: do not advertise it (and drop what it registered before failing)
            sub._name_parser_map.clear()
            sub._name_parser_map.update(before[0])
            sub._choices_actions[:] = before[1]
            if exc.name != module_name:
                missing.append(f"{name} (needs {exc.name.split('.')[0]})")
    if missing:
        parser.epilog = f"not available in this install: {', '.join(missing)}"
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
        sys.stdout.flush()  # a closed pipe (`chi0 data info DS | head`) surfaces here, inside the try
    except BrokenPipeError:
        # The reader went away: stop quietly, as `head` and friends expect (no traceback at exit either).
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, what a shell reports for a command killed by a closed pipe
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        if not getattr(exc, "one_line", False):  # a robot's fault says what happened in one line (PiperFault)
            raise
        print(f"chi0: error: {exc}", file=sys.stderr)
        return 1
    except (ValueError, FileNotFoundError, FileExistsError, KeyError, PermissionError, ConnectionError,
            ImportError, TimeoutError) as exc:
        # Library errors already name the file/key/shape (a ConnectionError: the server or Ray cluster
        # that is not answering; an ImportError: the optional extra to install); no traceback.
        print(f"chi0: error: {exc}", file=sys.stderr)
        return 1
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
