"""A stand-in for an openpi policy server: openpi's serving loop over openpi's own wire codec.

openpi (not on the package index) serves a JAX policy with `openpi.serving.websocket_policy_server.
WebsocketPolicyServer`: on connect it sends the policy's metadata, then for each message it unpacks the
observation with `openpi_client.msgpack_numpy`, calls `policy.infer(obs)`, adds `server_timing` and sends
the packed result; an exception is sent as a text frame and the connection closed. This class does the
same with `websockets`' threaded server and `openpi_client.msgpack_numpy` (the codec openpi uses), so
`chi0 deploy --policy ws://…` is exercised against the protocol a lab's own openpi server speaks.
"""

from __future__ import annotations

import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

from openpi_client import msgpack_numpy
from websockets.exceptions import ConnectionClosed
from websockets.sync.server import Server, ServerConnection, serve


class OpenpiStandIn:
    """Serve `infer(obs) -> {"actions": [H, A]}` on 127.0.0.1:`port` (0 = any free port) as openpi does."""

    def __init__(self, infer: Callable[[dict[str, Any]], dict[str, Any]], metadata: dict[str, Any] | None = None,
                 port: int = 0) -> None:
        self.infer = infer
        self.metadata = metadata or {}
        self.observations: list[dict[str, Any]] = []
        self._server: Server = serve(self._handle, "127.0.0.1", port, compression=None, max_size=None)
        self.port = int(self._server.socket.getsockname()[1])
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)

    def __enter__(self) -> OpenpiStandIn:
        self._thread.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self._server.shutdown()
        self._thread.join(timeout=5)

    def _handle(self, ws: ServerConnection) -> None:
        packer = msgpack_numpy.Packer()
        ws.send(packer.pack(self.metadata))
        while True:
            try:
                raw = ws.recv()
            except ConnectionClosed:
                return
            try:
                t0 = time.monotonic()
                obs = msgpack_numpy.unpackb(raw)
                self.observations.append(obs)
                action = dict(self.infer(obs))
                action["server_timing"] = {"infer_ms": 1000 * (time.monotonic() - t0)}
                ws.send(packer.pack(action))
            except ConnectionClosed:
                return
            except Exception:
                ws.send(traceback.format_exc())
                ws.close()
                return
