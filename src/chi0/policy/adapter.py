"""`load_policy(path) -> Policy`: a checkpoint folder behind the `Policy` protocol (numpy in, chunk out).

The adapter checks every observation against what the checkpoint expects with `chi0.observation`'s
checks (the server's and DAgger's) and names the key and shape on a mismatch, so a wrong camera or state layout fails loudly at the
first call instead of producing plausible garbage.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chi0.keys import ENV_KEY, STATE_KEY, camera_name, split_task
from chi0.observation import MissingKey, check_image, check_vector, to_float32
from chi0.policy.checkpoint import load_checkpoint
from chi0.policy.model import FlowMatchingPolicy
from chi0.policy.protocol import (
    Indicator,
    Observation,
    PolicyMetadata,
    check_delay,
    check_indicator,
    check_prefix,
)
from chi0.utils import get_logger
from chi0.utils.images import image_to_tensor

log = get_logger(__name__)


class FlowPolicyAdapter:
    """Serves a `FlowMatchingPolicy` through the `Policy` protocol.

    cfg_scale: None = plain conditioning on the indicator; β = classifier-free guidance
    (used only when an indicator is given). default_indicator applies when a call passes
    none (e.g. "positive" for an advantage-conditioned policy at deployment). noise_scale
    scales the initial noise of sampling (1 = the trained distribution; 0 = deterministic,
    the flow's "mean" chunk, often steadier for closed-loop control).
    """

    def __init__(self, model: FlowMatchingPolicy, *, num_steps: int | None = None,
                 cfg_scale: float | None = None, rtc: str = "auto", max_guidance: float | None = None,
                 default_indicator: Indicator = None, seed: int | None = None, noise_scale: float = 1.0,
                 source: str = "") -> None:
        self.model = model.eval()
        self.noise_scale = float(noise_scale)
        self.num_steps = num_steps
        self.cfg_scale = cfg_scale
        self.rtc = rtc
        self.max_guidance = max_guidance
        self.default_indicator = default_indicator
        self.source = source
        self._gen = torch.Generator(device="cpu")
        self._gen.manual_seed(int(seed) if seed is not None else int(torch.randint(0, 2**31 - 1, ()).item()))
        cfg = model.config
        self._metadata = PolicyMetadata(
            action_dim=cfg.action_dim, chunk_length=cfg.chunk_length, control_rate_hz=cfg.control_rate_hz,
            state_dim=cfg.state_dim,
            cameras=tuple(camera_name(c) for c in cfg.cameras),
            extra={"policy_type": "flow_matching", "image_keys": list(cfg.cameras),
                   "image_shape": list(cfg.image_shape), "env_state_dim": cfg.env_state_dim,
                   "privileged_state": bool(cfg.cameras) and cfg.env_state_dim > 0,
                   "advantage_conditioned": cfg.advantage_conditioned,
                   "train_rtc_max_delay": cfg.train_rtc_max_delay, "action_mode": cfg.action_mode,
                   "num_steps": num_steps or cfg.num_steps, "tasks": list(cfg.tasks), "checkpoint": source},
        )

    def reseed(self, seed: int) -> None:
        """Restart the sampling noise from `seed`: a trial seeded this way draws the same noise
        whichever trials ran before it in this process (shards, backends and reruns agree)."""
        self._gen.manual_seed(int(seed))

    def noise_stream(self, seed: int) -> torch.Generator:
        """A private noise generator that draws what `reseed(seed)` then `predict_chunk` calls would:
        batched trials give each environment one, so its chunk k gets the noise of (seed, k)."""
        gen = torch.Generator(device="cpu")
        gen.manual_seed(int(seed))
        return gen

    @property
    def metadata(self) -> PolicyMetadata:
        return self._metadata

    def _require(self, observation: Observation, key: str) -> np.ndarray:
        if key not in observation:
            raise MissingKey(f"{key}: missing (checkpoint {self.source or '?'} expects keys {self.expected_keys()})")
        return np.asarray(observation[key])

    def _vector(self, observation: Observation, key: str, dim: int) -> torch.Tensor:
        return torch.from_numpy(to_float32(check_vector(self._require(observation, key), key, dim)))[None]

    def expected_keys(self) -> list[str]:
        cfg = self.model.config
        return [STATE_KEY] + ([ENV_KEY] if cfg.env_state_dim > 0 else []) + list(cfg.cameras)

    def to_batch(self, observation: Observation) -> dict[str, Any]:
        """One observation (numpy, images uint8 HWC) -> a batch of one in the model's input format."""
        cfg = self.model.config
        batch: dict[str, Any] = {STATE_KEY: self._vector(observation, STATE_KEY, cfg.state_dim)}
        if cfg.env_state_dim > 0:
            batch[ENV_KEY] = self._vector(observation, ENV_KEY, cfg.env_state_dim)
        for cam in cfg.cameras:
            img = self._require(observation, cam)
            if check_image(img, cam, (cfg.image_shape[1], cfg.image_shape[2])):  # CHW, as openpi clients send
                img = img.transpose(1, 2, 0)
            batch[cam] = image_to_tensor(img)[None]
        batch["task"] = [self.task_of(observation)]
        return batch

    def task_of(self, observation: Observation) -> str:
        """The prompt for this observation. Without a `task`, a checkpoint trained on one task uses that task
        (said once) and one trained on several refuses; a task the checkpoint never saw is warned about once.
        Never a silent fall-back to a prompt the policy was not trained on (such as the empty one)."""
        trained = [t for t in self.model.config.tasks if t]
        task = str(observation.get("task") or "")
        if not task:
            if len(trained) > 1:
                raise KeyError(f"observation: missing 'task'; checkpoint {self.source or '?'} was trained on "
                               f"{len(trained)} tasks {trained}: name one")
            if trained:
                if not getattr(self, "_said_default", False):
                    log.info("observation has no 'task': using the checkpoint's training task %r", trained[0])
                    self._said_default = True
                return trained[0]
            return task
        if trained and split_task(task)[0] not in trained and not getattr(self, "_said_unknown", False):
            log.warning("task %r is not one checkpoint %s was trained on (%s); its prompt is outside the "
                        "training distribution", task, self.source or "?", trained)
            self._said_unknown = True
        return task

    def predict_chunk(self, observation: Observation, *, prefix: np.ndarray | None = None, delay: int = 0,
                      indicator: Indicator = None) -> np.ndarray:
        return self.predict_chunks([observation], prefixes=[prefix], delays=[delay], indicator=indicator,
                                   generators=[self._gen])[0]

    def predict_chunks(self, observations: Sequence[Observation], *,
                       prefixes: Sequence[np.ndarray | None] | None = None, delays: Sequence[int] | None = None,
                       indicator: Indicator = None, generators: Sequence[torch.Generator] | None = None
                       ) -> np.ndarray:
        """Chunks `[B, H, A]` for B observations in batched model calls; row i equals `predict_chunk`
        of observation i with prefix i and delay i drawing its noise from `generators[i]`.

        Each row draws its own noise from its own generator (default: this adapter's, in row
        order), so a row's chunk does not depend on which other rows share the call. Rows are
        grouped by prefix length and delay (the sampler takes one of each per call); within a
        group the model's per-row arithmetic is the same at every batch size (tests check it).
        """
        cfg = self.model.config
        n = len(observations)
        prefixes = list(prefixes) if prefixes is not None else [None] * n
        delays = list(delays) if delays is not None else [0] * n
        gens = list(generators) if generators is not None else [self._gen] * n
        if not (len(prefixes) == len(delays) == len(gens) == n):
            raise ValueError(f"predict_chunks: {n} observations but {len(prefixes)} prefixes, {len(delays)} "
                             f"delays and {len(gens)} generators")
        indicator = check_indicator(self.default_indicator if indicator is None else indicator)
        groups: dict[tuple[int, int], list[int]] = {}
        pres: list[np.ndarray | None] = []
        noises: list[torch.Tensor] = []
        rows_in = []
        for i in range(n):
            rows_in.append(self.to_batch(observations[i]))
            pre = None if prefixes[i] is None else check_prefix(prefixes[i], cfg.action_dim)
            if pre is not None and len(pre) == 0:
                pre = None
            d = check_delay(delays[i])
            pres.append(pre)
            noises.append(torch.randn((1, cfg.chunk_length, cfg.action_dim), generator=gens[i]) * self.noise_scale)
            groups.setdefault((-1 if pre is None else len(pre), d), []).append(i)
        out = np.empty((n, cfg.chunk_length, cfg.action_dim), dtype=np.float32)
        for (plen, d), rows in groups.items():
            batch = collate([rows_in[i] for i in rows])
            prefix = None if plen < 0 else torch.from_numpy(np.stack([pres[i] for i in rows]))  # type: ignore[misc]
            chunk = self.model.sample(batch, noise=torch.cat([noises[i] for i in rows]), num_steps=self.num_steps,
                                      indicator=indicator, cfg_scale=self.cfg_scale if indicator is not None else None,
                                      prefix=prefix, delay=d, rtc=self.rtc, max_guidance=self.max_guidance)
            out[rows] = chunk.detach().cpu().numpy().astype(np.float32)
        return out


def collate(batches: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batches of one from `FlowPolicyAdapter.to_batch` -> one batch (tensors stacked, task lists joined)."""
    out: dict[str, Any] = {}
    for key, first in batches[0].items():
        out[key] = torch.cat([b[key] for b in batches]) if isinstance(first, torch.Tensor) else \
            [v for b in batches for v in b[key]]
    return out


def load_policy(path: str | os.PathLike[str], *, device: str = "cpu", num_steps: int | None = None,
                cfg_scale: float | None = None, rtc: str = "auto", max_guidance: float | None = None,
                default_indicator: Indicator = None, seed: int | None = None, noise_scale: float = 1.0
                ) -> FlowPolicyAdapter:
    """Load a checkpoint folder as a `Policy` (see `FlowPolicyAdapter` for the options)."""
    model = load_checkpoint(path, map_location=device)
    assert isinstance(model, FlowMatchingPolicy)
    return FlowPolicyAdapter(model, num_steps=num_steps, cfg_scale=cfg_scale, rtc=rtc,
                             max_guidance=max_guidance, default_indicator=default_indicator, seed=seed,
                             noise_scale=noise_scale, source=str(Path(path)))
