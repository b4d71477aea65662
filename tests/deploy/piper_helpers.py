"""Shared by the Piper tests: fake firmware on fresh virtual CAN channels and a closed-loop policy."""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Iterator

import numpy as np

from chi0.policy.protocol import PolicyMetadata

_ids = itertools.count()


def fresh_channels(n: int = 2) -> list[str]:
    """Unique virtual channel names: piper_sdk keeps one interface per channel name per process."""
    return [f"vcan_test_{next(_ids)}" for _ in range(n)]


@contextlib.contextmanager
def fake_rig(n_arms: int = 2, **firmware_kw) -> Iterator[tuple[list, dict[str, str]]]:
    from chi0.deploy.robots.piper_fake import FakePiperFirmware

    # 100 Hz feedback (the arm sends 200): the SDK parses every frame in Python, and on a loaded
    # 2-core test machine 200 Hz × 2 arms starved the reader threads into stale feedback
    firmware_kw.setdefault("rate_hz", 100.0)
    channels = fresh_channels(n_arms)
    firmwares = [FakePiperFirmware(ch, **firmware_kw).start() for ch in channels]
    try:
        yield firmwares, dict(zip(("left", "right"), channels))
    finally:
        for fw in firmwares:
            fw.stop()


class TowardTarget:
    """A closed-loop policy: each chunk goes from the observed state toward `target` in H steps."""

    def __init__(self, target: np.ndarray, chunk_length: int = 20) -> None:
        self.target = np.asarray(target, np.float32)
        self.calls = 0
        self._meta = PolicyMetadata(action_dim=self.target.shape[0], chunk_length=chunk_length, control_rate_hz=50)

    @property
    def metadata(self) -> PolicyMetadata:
        return self._meta

    def predict_chunk(self, observation, *, prefix=None, delay=0, indicator=None) -> np.ndarray:
        self.calls += 1
        state = np.asarray(observation["observation.state"], np.float32)
        w = np.linspace(1.0 / self._meta.chunk_length, 1.0, self._meta.chunk_length, dtype=np.float32)[:, None]
        return (1 - w) * state + w * self.target


def rig_config(arms: dict[str, str], **kw):
    """A `PiperConfig` for the fake firmware on a loaded test machine.

    The fake firmware is Python threads sharing a GIL with the SDK's reader threads and the test, so
    feedback can be late by a few hundred ms when the machine is busy: staleness, hold and bus
    limits are wider than the real arm's 200 Hz defaults, except where a test sets its own. Parking
    runs at full speed so each stop takes a fraction of a second.
    """
    from chi0.deploy.robots.piper import PiperConfig

    kw.setdefault("stale_after_s", 0.3)
    kw.setdefault("max_hold_s", 5.0)
    kw.setdefault("bus_timeout_s", 5.0)
    kw.setdefault("enable_timeout_s", 3.0)
    kw.setdefault("park_speed_rad_s", 3.0)
    kw.setdefault("park_speed_percent", 100)
    kw.setdefault("speed_percent", 100)
    kw.setdefault("max_joint_speed_rad_s", 3.0)
    return PiperConfig(arms=arms, interface="virtual", **kw)


RAISED_MDEG = [10_000, 60_000, -50_000, 5_000, 20_000, 30_000]
"""A pose well off the table (j2 60°, j3 -50°): a disable here drops the arm."""


def unplug_adapter(arm) -> None:
    """The driver's USB-CAN adapter goes away: its python-can send bus is shut down, so every send
    the SDK makes fails (`SendCanMessage` returns SEND_MESSAGE_FAILED) — what an adapter unplugged
    or in bus-off gives. (piper_sdk 0.6.0/0.6.1 share one bus for both directions: feedback stops too.)"""
    bus = arm.sdk.GetCanBus()
    (getattr(bus, "send_bus", None) or bus.bus).shutdown()
