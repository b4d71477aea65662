"""`chi0 serve`: a policy checkpoint behind openpi's websocket protocol (see docs/deploy.md)."""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import os
import sys

from chi0.cli.args import non_negative_float, port, positive_float, positive_int
from chi0.deploy.indicator import check_cfg_scale, resolve_indicator
from chi0.deploy.jobs import load_any_policy
from chi0.deploy.serve.server import PolicyServer, ServerConfig


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _run(args: argparse.Namespace) -> int:
    api_key = args.api_key or os.environ.get("CHI0_API_KEY") or None
    if not _is_loopback(args.host) and not api_key:
        print(f"chi0 serve: warning: listening on {args.host} without an API key (set --api-key or "
              "CHI0_API_KEY)", file=sys.stderr)
    check_cfg_scale(args.policy, args.cfg_scale)
    policy = load_any_policy(args.policy, seed=args.seed, num_steps=args.num_steps, cfg_scale=args.cfg_scale)
    indicator, note = resolve_indicator(policy, args.indicator)
    if hasattr(policy, "default_indicator"):
        policy.default_indicator = indicator  # used when a request names none
    print(f"chi0 serve: {note} (requests may name their own)", flush=True)
    server = PolicyServer(policy, ServerConfig(
        host=args.host, port=args.port, api_key=api_key, max_message_bytes=int(args.max_message_mb * 1024 * 1024),
        max_connections=args.max_connections, idle_timeout_s=args.idle_timeout or None,
        frame_timeout_s=args.frame_timeout or None, max_elements=args.max_elements))
    print(f"chi0 serve: {args.policy} on ws://{args.host}:{args.port} (health: /healthz)", flush=True)
    try:
        asyncio.run(server.serve_forever())
    except OSError as exc:  # bind failures: address not on this machine, port taken, no permission
        raise ValueError(f"--host {args.host} --port {args.port}: cannot listen there ({exc.strerror or exc})") from None
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="serve a policy checkpoint over openpi's websocket protocol")
    p.add_argument("--policy", required=True, help="chi0 checkpoint folder")
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback only)")
    p.add_argument("--port", type=port, default=8000)
    p.add_argument("--api-key", default=None, help="require 'Authorization: Api-Key KEY' (or set CHI0_API_KEY)")
    p.add_argument("--max-message-mb", type=positive_float, default=8.0,
                   help="largest accepted request (MiB, default 8)")
    p.add_argument("--max-connections", type=positive_int, default=32,
                   help="open connections at most; more get HTTP 503 (default 32)")
    p.add_argument("--idle-timeout", type=non_negative_float, default=300.0, metavar="SECONDS",
                   help="close a connection with no request for this long (0: never; default 300)")
    p.add_argument("--frame-timeout", type=non_negative_float, default=20.0, metavar="SECONDS",
                   help="close a connection whose request stays incomplete this long (0: never; default 20)")
    p.add_argument("--max-elements", type=positive_int, default=10_000,
                   help="most decoded items in one request (default 10000)")
    p.add_argument("--num-steps", type=int, default=None, help="flow sampling steps (default: checkpoint's)")
    p.add_argument("--indicator", choices=("positive", "negative", "none"), default=None,
                   help="advantage indicator used when a request gives none (default: positive for an "
                        "advantage-conditioned checkpoint, else none)")
    p.add_argument("--cfg-scale", type=float, default=None, metavar="W",
                   help="classifier-free guidance weight for an advantage-conditioned checkpoint (default: none)")
    p.add_argument("--seed", type=int, default=0, help="sampling noise seed")
    p.set_defaults(handler=_run)
