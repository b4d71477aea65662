"""A `Policy` backed by any openpi-protocol websocket server (chi0's, openpi's, the χ0 reference's).

It reconnects on the next call after the server went away and raises `PolicyUnavailable` while it
is unreachable, which is exactly what the runtime's hold-and-retry logic expects.
"""

from __future__ import annotations

import contextlib
import inspect
import threading
import time
from typing import Any, Literal

import numpy as np
from websockets.exceptions import InvalidStatus, InvalidURI, WebSocketException
from websockets.sync.client import ClientConnection, connect

from chi0.deploy.episode import PolicyUnavailable
from chi0.deploy.serve.codec import DecodeError, packb, unpackb
from chi0.keys import TASK_KEY, with_indicator
from chi0.observation import to_openpi
from chi0.policy.protocol import Indicator, Observation, PolicyMetadata
from chi0.utils import get_logger

__all__ = ["PolicyServerDown", "ServerError", "WebsocketPolicy", "connect_waiting"]

log = get_logger(__name__)

# websockets >= 17.1 wants `with connect(...)`; a long-lived client says so with legacy=True.
_CONNECT_KW = {"legacy": True} if "legacy" in inspect.signature(connect).parameters else {}


class ServerError(RuntimeError):
    """The server answered the request with an error (a text frame)."""


class PolicyServerDown(PolicyUnavailable):
    """No server answered within the wait allowed at start; the message is one line for the user."""


ObsFormat = Literal["lerobot", "openpi"]


class WebsocketPolicy:
    """`Policy` protocol over openpi's websocket protocol.

    `obs_format="lerobot"` sends chi0/LeRobot keys unchanged (chi0 servers); `"openpi"` sends
    `state`, `images: {cam: CHW uint8}` and `prompt` as openpi's ALOHA-style servers expect. RTC
    `prefix`/`delay` are sent only to servers whose metadata says `accepts_prefix`; to other servers
    an indicator is appended to the prompt the way the χ0 reference does (", Advantage: positive").
    """

    def __init__(
        self,
        url: str,
        *,
        api_key: str | None = None,
        obs_format: ObsFormat = "lerobot",
        timeout_s: float = 30.0,
        action_dim: int | None = None,
        chunk_length: int | None = None,
        connect_now: bool = True,
    ) -> None:
        if not url.startswith(("ws://", "wss://")):
            raise ValueError(f"policy url: expected ws://HOST:PORT, got {url!r}")
        self.url = url
        self.api_key = api_key
        self.obs_format = obs_format
        self.timeout_s = timeout_s
        self._overrides = {"action_dim": action_dim, "chunk_length": chunk_length}
        self._ws: ClientConnection | None = None
        self.server_metadata: dict[str, Any] = {}
        self._metadata: PolicyMetadata | None = None
        self._lock = threading.Lock()
        self.last_server_timing: dict[str, Any] = {}
        if connect_now:
            self._connect()

    # -- connection ------------------------------------------------------------------------------
    def _connect(self) -> ClientConnection:
        headers = {"Authorization": f"Api-Key {self.api_key}"} if self.api_key else None
        try:
            ws = connect(
                self.url,
                additional_headers=headers,
                compression=None,
                max_size=None,
                open_timeout=self.timeout_s,
                close_timeout=1.0,
                **_CONNECT_KW,
            )
        except InvalidStatus as exc:
            status = exc.response.status_code
            if status == 401:
                raise PermissionError(
                    f"{self.url}: server rejected the API key (HTTP 401)" if self.api_key else
                    f"{self.url}: the server needs an API key (HTTP 401); pass --api-key KEY or set CHI0_API_KEY"
                ) from None
            raise PolicyUnavailable(f"{self.url}: handshake refused (HTTP {status})") from None
        except InvalidURI as exc:
            raise ValueError(f"policy url: {exc}") from None
        except (OSError, WebSocketException, TimeoutError, EOFError) as exc:
            # every transport failure, including a reset mid-handshake (ConnectionClosedError), means
            # "the server is not there right now" — never a crash of the caller
            raise PolicyUnavailable(f"{self.url}: cannot connect ({type(exc).__name__}: {exc})") from None
        try:
            meta = unpackb(ws.recv(timeout=self.timeout_s))
        except (OSError, WebSocketException, TimeoutError, DecodeError) as exc:
            ws.close()
            raise PolicyUnavailable(f"{self.url}: no metadata on connect ({type(exc).__name__}: {exc})") from None
        self._ws = ws
        self.server_metadata = meta if isinstance(meta, dict) else {}
        self._metadata = self._parse_metadata(self.server_metadata)
        return ws

    def _parse_metadata(self, meta: dict[str, Any]) -> PolicyMetadata:
        def pick(key: str) -> Any:
            return self._overrides.get(key) or meta.get(key)

        action_dim, chunk_length = pick("action_dim"), pick("chunk_length")
        return PolicyMetadata(
            action_dim=int(action_dim or 0),
            chunk_length=int(chunk_length or 0),
            control_rate_hz=float(meta.get("control_rate_hz") or 50.0),
            state_dim=meta.get("state_dim"),
            cameras=tuple(meta.get("cameras") or ()),
            extra={k: v for k, v in meta.items() if k not in PolicyMetadata.__dataclass_fields__},
        )

    @property
    def metadata(self) -> PolicyMetadata:
        if self._metadata is None:
            self._connect()
        assert self._metadata is not None
        return self._metadata

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def _drop(self) -> None:
        """Forget a broken connection; closing it may itself fail on a dead socket."""
        ws, self._ws = self._ws, None
        if ws is not None:
            with contextlib.suppress(Exception):  # the connection is already gone; nothing to report
                ws.close()

    # -- requests --------------------------------------------------------------------------------
    def _request(self, obs: Observation, prefix: np.ndarray | None, delay: int, indicator: Indicator) -> dict:
        msg: dict[str, Any]
        if self.obs_format == "openpi":
            msg = to_openpi(obs, indicator=indicator)
        else:
            msg = {k: (np.asarray(v) if isinstance(v, list) else v) for k, v in obs.items()}
            if self.server_metadata.get("accepts_prefix"):
                if prefix is not None:
                    msg["prefix"] = np.asarray(prefix, dtype=np.float32)
                msg["delay"] = int(delay)
                msg["indicator"] = indicator
            elif indicator is not None:
                msg[TASK_KEY] = with_indicator(msg.get(TASK_KEY, ""), indicator)
        return msg

    def predict_chunk(
        self,
        observation: Observation,
        *,
        prefix: np.ndarray | None = None,
        delay: int = 0,
        indicator: Indicator = None,
    ) -> np.ndarray:
        with self._lock:
            ws = self._ws or self._connect()
            payload = packb(self._request(observation, prefix, delay, indicator))
            try:
                ws.send(payload)
                reply = ws.recv(timeout=self.timeout_s)
                out = None if isinstance(reply, str) else unpackb(reply)
            except (OSError, WebSocketException, TimeoutError, EOFError, DecodeError) as exc:
                self._drop()  # a late or garbled reply must never be read as the answer to the next request
                raise PolicyUnavailable(f"{self.url}: connection lost ({type(exc).__name__}: {exc})") from None
        if isinstance(reply, str):
            if reply.startswith("policy error"):  # the server could not produce a usable chunk this time
                raise PolicyUnavailable(f"{self.url}: {reply.strip()}")
            raise ServerError(f"{self.url}: {reply.strip()}")
        if not isinstance(out, dict) or "actions" not in out:
            raise ServerError(f"{self.url}: reply has no 'actions' (keys: {list(out) if isinstance(out, dict) else out!r})")
        self.last_server_timing = dict(out.get("server_timing") or {})
        actions = np.asarray(out["actions"], dtype=np.float32)
        if actions.ndim != 2:
            raise ServerError(f"{self.url}: 'actions' has shape {list(actions.shape)}, expected [H, A]")
        return actions


def connect_waiting(url: str, *, wait_s: float = 10.0, **kwargs: Any) -> WebsocketPolicy:
    """Connect to `url`, retrying with backoff (0.2 s doubling to 2 s) for at most `wait_s` seconds.

    A deploy started just before its server (or while it restarts) should wait rather than fail, but
    never forever: after `wait_s` it raises `PolicyServerDown` whose message says what to check.
    """
    deadline = time.monotonic() + max(0.0, wait_s)
    pause, announced = 0.2, False
    while True:
        try:
            return WebsocketPolicy(url, **kwargs)
        except PolicyUnavailable as exc:
            left = deadline - time.monotonic()
            if left <= 0:
                raise PolicyServerDown(f"{url}: no policy server answering after {wait_s:g}s ({exc}); "
                                       "is `chi0 serve` running there?") from None
            if not announced:
                log.warning("waiting up to %gs for the policy server at %s ...", wait_s, url)
                announced = True
            time.sleep(min(pause, left))
            pause = min(2 * pause, 2.0)
