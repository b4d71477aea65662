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
