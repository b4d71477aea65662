"""`FlowMatchingPolicy`: a π0-style flow-matching action-chunk policy small enough for a CPU.

Observation tokens (state MLP, environment-state MLP, one token per camera from a small
CNN or a pretrained backbone, a task embedding and an advantage-indicator embedding)
condition an action expert: a transformer over the H action tokens, each carrying its
noisy action and flow time (π0's action-time MLP). Training regresses the velocity
`noise − action` at x_t = t·noise + (1 − t)·action with t ~ Beta(1.5, 1) scaled to
[0.001, 1]; sampling integrates N Euler steps from t = 1 to 0.

Inputs are raw dataset values; normalisation (and delta actions) happens inside, with
statistics held as non-persistent buffers and stored in `stats.safetensors`.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from chi0.keys import ACTION_KEY, ACTION_PAD_KEY, ENV_KEY, INDICATOR_KEY, STATE_KEY, split_task
from chi0.policy.backbone import SmallCNN, build_backbone, load_backbone
from chi0.policy.config import PolicyConfig
from chi0.policy.normalize import Normalizer
from chi0.policy.rtc import guidance_weight, prefix_weights

INDICATOR_IDS = {None: 0, "none": 0, "positive": 1, "negative": 2}


def task_bucket(task: str, buckets: int) -> int:
    """Stable hash bucket of a task string (identical in every process, subset and run)."""
    return zlib.crc32(split_task(task)[0].strip().encode("utf-8")) % buckets


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.SiLU(), nn.Linear(d_hidden, d_out))


ROW_BLOCK = 64
"""Rows per GEMM while sampling: every product runs on exactly this many rows (`rowwise`)."""


def rowwise(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """`module(x)` for a Linear or a Sequential of Linears and activations on `[B, D]`, with each
    row's result independent of B.

    A 2-D `Linear` is one GEMM whose kernel (and so its summation order) BLAS picks by the number
    of rows, so a row of a batch of 40 differs from the same row alone at rounding level — and a
    closed-loop trial amplifies that into a different trajectory. Here every GEMM has exactly
    `ROW_BLOCK` rows (the batch cut into blocks, the last one padded with zeros), so the same
    kernel computes every row whatever B is, and a row's sum does not depend on its place in the
    block or on the other rows (`tests/policy/test_experts.py` checks batches that cross a block).
    Used by `sample`, so batched trials equal one-at-a-time trials exactly; training keeps the
    plain GEMM. (One `bmm` of B one-row products gave the same guarantee at twice the cost: it was
    half of a sampling call.)
    """
    if isinstance(module, nn.Sequential):
        for layer in module:
            x = rowwise(layer, x)
        return x
    if isinstance(module, nn.Linear) and x.dim() == 2:
        n, full = x.shape[0], x.shape[0] - x.shape[0] % ROW_BLOCK
        if torch.is_grad_enabled():  # RTC guidance differentiates through sampling: out= has no autograd
            x = F.pad(x, (0, 0, 0, -n % ROW_BLOCK))
            return torch.cat([F.linear(x[i:i + ROW_BLOCK], module.weight, module.bias)
                              for i in range(0, x.shape[0], ROW_BLOCK)])[:n]
        # the whole blocks straight into one output (what F.linear runs: addmm with the bias), only the last,
        # short block padded: no padded copy of the input and no concatenation (an eighth of a sampling call)
        out = x.new_empty(n, module.out_features)
        w_t = module.weight.t()
        for i in range(0, full, ROW_BLOCK):
            if module.bias is None:
                torch.mm(x[i:i + ROW_BLOCK], w_t, out=out[i:i + ROW_BLOCK])
            else:
                torch.addmm(module.bias, x[i:i + ROW_BLOCK], w_t, out=out[i:i + ROW_BLOCK])
        if full < n:
            tail = F.pad(x[full:], (0, 0, 0, ROW_BLOCK - (n - full)))
            out[full:] = F.linear(tail, module.weight, module.bias)[: n - full]
        return out
    if isinstance(module, nn.Linear) and x.dim() == 3:  # [B, T, D]: every (item, token) row alone too
        return rowwise(module, x.reshape(-1, x.shape[-1])).reshape(*x.shape[:-1], module.out_features)
    return module(x)


def per_image(fn: Any, img: torch.Tensor) -> torch.Tensor:
    """`fn(img)` one image at a time: oneDNN picks convolution kernels by batch size too, so an
    image's features must be computed alone to be the same in a batch of one and of many."""
    return torch.cat([fn(img[i : i + 1]) for i in range(img.shape[0])])


def time_embedding(t: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """π0's sine-cosine embedding of flow time `t` (any shape) -> `[..., dim]`."""
    half = dim // 2
    frac = torch.linspace(0.0, 1.0, half, device=t.device, dtype=torch.float32)
    period = min_period * (max_period / min_period) ** frac
    ang = t.float()[..., None] / period * (2 * math.pi)
    return torch.cat([torch.sin(ang), torch.cos(ang)], dim=-1)


class ExpertBlock(nn.Module):
    """A pre-norm transformer block (the math of `nn.TransformerEncoderLayer(norm_first=True, gelu)`), written
    out so that every product can run row by row while sampling (`rowwise`): the stock layer's GEMMs over
    B × T rows pick their kernels by B, and with 10-token chunks that showed up as batch-dependent rounding."""

    def __init__(self, dim: int, heads: int, hidden: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, *, per_row: bool = False) -> torch.Tensor:
        lin = rowwise if per_row else (lambda m, v: m(v))
        b, t, d = x.shape
        # contiguous heads: a batched product over strided views also picked its kernel by batch size
        q, k, v = lin(self.qkv, self.norm1(x)).reshape(b, t, 3, self.heads, d // self.heads).permute(
            2, 0, 3, 1, 4).contiguous()
        scale = 1.0 / math.sqrt(d // self.heads)
        if per_row:  # products as elementwise sums over the innermost dim: the same order at any batch size
            att = torch.softmax((q[..., :, None, :] * k[..., None, :, :]).sum(-1) * scale, dim=-1)
            mixed = (att[..., :, None, :] * v.transpose(-1, -2).contiguous()[..., None, :, :]).sum(-1)
        else:
            att = torch.softmax(q @ k.transpose(-1, -2) * scale, dim=-1)
            mixed = att @ v
        x = x + self.drop(lin(self.proj, mixed.transpose(1, 2).reshape(b, t, d)))
        return x + self.drop(lin(self.fc2, F.gelu(lin(self.fc1, self.norm2(x)))))


def gated_velocity(y: torch.Tensor, x_t: torch.Tensor) -> torch.Tensor:
    """Velocity `o + g * x_t` from an expert output `y = [o | g]` `[B, H, 2A]`: the noisy input reaches the
    output past the expert's width (at t = 1 the target velocity is mostly the input noise itself)."""
    o, g = y.chunk(2, dim=-1)
    return o + g * x_t.to(y.dtype)


class FlowMLP(nn.Module):
    """The cheap action expert: one residual MLP over the whole flattened chunk, conditioned on the flattened
    observation tokens and the flow time (DP-MLP style). On low-dimensional tasks it learns as well as
    attention over action tokens at a fraction of the cost: a training step is a handful of large GEMMs
    instead of attention over 50 tokens per sample, which is what a CPU does fastest."""

    def __init__(self, ctx_dim: int, horizon: int, action_dim: int, width: int, depth: int, time_dim: int, *,
                 input_skip: bool = True) -> None:
        super().__init__()
        self.horizon, self.action_dim, self.time_dim, self.input_skip = horizon, action_dim, time_dim, input_skip
        self.inp = nn.Linear(ctx_dim + horizon * action_dim + time_dim + horizon, width)
        self.blocks = nn.ModuleList(
            nn.Sequential(nn.LayerNorm(width), nn.Linear(width, 2 * width), nn.SiLU(), nn.Linear(2 * width, width))
            for _ in range(depth))
        self.out_norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, (2 if input_skip else 1) * horizon * action_dim)

    def forward(self, x_t: torch.Tensor, t_tok: torch.Tensor, ctx: torch.Tensor, *, per_row: bool = False
                ) -> torch.Tensor:
        b = x_t.shape[0]
        lin = rowwise if per_row else (lambda m, x: m(x))
        # per-action times ride along raw: training-time RTC holds a prefix clean (t = 0) inside one chunk
        te = time_embedding(t_tok.mean(-1), self.time_dim).to(x_t.dtype)
        h = lin(self.inp, torch.cat([ctx.to(x_t.dtype), x_t.reshape(b, -1), te, t_tok.to(x_t.dtype)], dim=-1))
        for block in self.blocks:
            h = h + lin(block, h)
        y = lin(self.out, self.out_norm(h)).reshape(b, self.horizon, -1)
        return gated_velocity(y, x_t) if self.input_skip else y


class FlowMatchingPolicy(nn.Module):
    """The built-in chunk policy; `compute_loss` for training, `sample` for inference."""

    def __init__(self, config: PolicyConfig, stats: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        super().__init__()
        self.config = cfg = config
        self._rowwise = False  # True while sampling: per-row 2-D linears (see `rowwise`)
        d = cfg.dim
        self.state_norm = Normalizer(cfg.state_dim, cfg.norm_mode, cfg.norm_min_scale)
        self.action_norm = Normalizer(cfg.action_dim, cfg.norm_mode, cfg.norm_min_scale)
        self.env_norm = Normalizer(cfg.env_state_dim, cfg.norm_mode, cfg.norm_min_scale) \
            if cfg.env_state_dim > 0 else None
        self.state_proj = _mlp(cfg.state_dim, d, d)
        self.env_proj = _mlp(cfg.env_state_dim, d, d) if cfg.env_state_dim > 0 else None

        # images: one encoder per camera (CNN), or one shared backbone + per-camera projections
        self.image_encoders = nn.ModuleList()
        self.backbone: nn.Module | None = None
        if cfg.cameras and cfg.image_encoder == "cnn":
            self.image_encoders.extend(SmallCNN(cfg.cnn_channels, d) for _ in cfg.cameras)
        elif cfg.cameras and cfg.image_encoder == "backbone":
            if cfg.backbone_config is None:
                if not cfg.backbone_path:
                    raise ValueError("policy.image_encoder='backbone' needs policy.backbone_path")
                self.backbone, arch = load_backbone(cfg.backbone_path)
                # recorded so the saved config.json rebuilds this architecture
                self.config = cfg = dataclasses.replace(cfg, backbone_config=arch)
            else:  # rebuilding from a checkpoint: weights come from model.safetensors
                self.backbone = build_backbone(cfg.backbone_config)
            if cfg.freeze_backbone:
                self.backbone.requires_grad_(False)
            out = self.backbone.out_dim  # type: ignore[union-attr]
            self.image_encoders.extend(nn.Linear(out, d) for _ in cfg.cameras)

        self.task_emb = nn.Embedding(cfg.task_buckets, d)
        self.indicator_emb = nn.Embedding(3, d)  # none / positive / negative
        n_ctx = 3 + (1 if self.env_proj is not None else 0) + len(cfg.cameras)
        self.ctx_pos = nn.Parameter(torch.randn(n_ctx, d) * 0.02)

        # a direct path from the observation to every action token speeds up learning a lot on small data
        self.ctx_to_actions = nn.Linear(n_ctx * d, d) if cfg.context_to_actions else None
        if cfg.expert == "mlp":
            self.mlp_expert = FlowMLP(n_ctx * d, cfg.chunk_length, cfg.action_dim, cfg.mlp_width, cfg.mlp_depth, d,
                                      input_skip=cfg.input_skip)
        else:
            p = cfg.patch
            self.action_in = nn.Linear(p * cfg.action_dim, d)
            # a token of p actions also sees each action's own flow time (training-time RTC holds some clean)
            self.patch_time_in = nn.Linear(p, d) if p > 1 else None
            self.action_time_mlp = _mlp(2 * d, d, d)
            self.action_pos = nn.Parameter(torch.randn(cfg.chunk_length // p, d) * 0.02)
            if p == 1 and not cfg.input_skip:  # transformer50, as every checkpoint before 2026-12-22 has it
                layer = nn.TransformerEncoderLayer(d, cfg.heads, int(d * cfg.mlp_ratio), cfg.dropout,
                                                   activation="gelu", batch_first=True, norm_first=True)
                self.expert = nn.TransformerEncoder(layer, cfg.depth, enable_nested_tensor=False)
            else:
                self.blocks = nn.ModuleList(ExpertBlock(d, cfg.heads, int(d * cfg.mlp_ratio), cfg.dropout)
                                            for _ in range(cfg.depth))
            self.out_norm = nn.LayerNorm(d)
            self.action_out = nn.Linear(d, (2 if cfg.input_skip else 1) * p * cfg.action_dim)
        if cfg.action_mode == "delta":
            mask = torch.ones(cfg.action_dim) if cfg.delta_mask is None else torch.tensor(cfg.delta_mask).float()
        else:
            mask = torch.zeros(cfg.action_dim)
        self.register_buffer("delta_mask", mask, persistent=False)
        if stats is not None:
            self.load_stats(stats)

    # ------------------------------------------------------------------ stats
    def _norms(self) -> dict[str, Normalizer]:
        out = {STATE_KEY: self.state_norm, ACTION_KEY: self.action_norm}
        if self.env_norm is not None:
            out[ENV_KEY] = self.env_norm
        return out

    def load_stats(self, stats: Mapping[str, Mapping[str, Any]]) -> None:
        """Load `{feature: {stat: array}}` for state, action (and environment state if used)."""
        for key, norm in self._norms().items():
            if key not in stats:
                raise KeyError(f"normalisation stats: missing feature {key!r} (have {sorted(stats)})")
            norm.load_stats(stats[key], key)

    def get_stats(self) -> dict[str, dict[str, torch.Tensor]]:
        return {key: norm.stats() for key, norm in self._norms().items()}

    # ------------------------------------------------------------------ inputs
    @property
    def device(self) -> torch.device:
        return self.ctx_pos.device

    def _state(self, batch: Mapping[str, Any]) -> torch.Tensor:
        if STATE_KEY not in batch:
            raise KeyError(f"batch: missing {STATE_KEY!r}")
        s = batch[STATE_KEY].to(self.device, torch.float32)
        if s.dim() == 3:  # [B, n_obs, S]: the model conditions on the latest observation
            s = s[:, -1]
        if s.dim() != 2 or s.shape[-1] != self.config.state_dim:
            raise ValueError(f"batch {STATE_KEY!r}: expected [B, {self.config.state_dim}], got {tuple(s.shape)}")
        return s

    def indicator_ids(self, batch: Mapping[str, Any], batch_size: int) -> torch.Tensor:
        """0 none / 1 positive / 2 negative per item, from the column or the task suffix."""
        ids = torch.zeros(batch_size, dtype=torch.long, device=self.device)
        if not self.config.advantage_conditioned:
            return ids
        if INDICATOR_KEY in batch:
            v = torch.as_tensor(batch[INDICATOR_KEY], device=self.device).reshape(batch_size)
            return torch.where(v.bool(), 1, 2).long()
        tasks = batch.get("task")
        if isinstance(tasks, Sequence) and not isinstance(tasks, str):
            for i, t in enumerate(tasks):
                ids[i] = INDICATOR_IDS[split_task(str(t))[1]]
        return ids

    def _task_ids(self, batch: Mapping[str, Any], batch_size: int) -> torch.Tensor:
        tasks = batch.get("task", "")
        if isinstance(tasks, str):
            tasks = [tasks] * batch_size
        if len(tasks) != batch_size:
            raise ValueError(f"batch 'task': expected {batch_size} strings, got {len(tasks)}")
        return torch.tensor([task_bucket(str(t), self.config.task_buckets) for t in tasks],
                            dtype=torch.long, device=self.device)

    def encode_context(self, batch: Mapping[str, Any], indicator: torch.Tensor) -> torch.Tensor:
        """Observation tokens `[B, C, dim]` for the action expert."""
        state = self._state(batch)
        b = state.shape[0]
        lin = rowwise if self._rowwise else (lambda m, x: m(x))
        tokens = [lin(self.state_proj, self.state_norm.normalize(state))]
        if self.env_proj is not None:
            if ENV_KEY not in batch:
                raise KeyError(f"batch: missing {ENV_KEY!r} (the policy was built with env_state_dim="
                               f"{self.config.env_state_dim})")
            env = batch[ENV_KEY].to(self.device, torch.float32)
            if env.dim() == 3:
                env = env[:, -1]
            tokens.append(lin(self.env_proj, self.env_norm.normalize(env)))  # type: ignore[arg-type,union-attr]
        for cam, enc in zip(self.config.cameras, self.image_encoders):
            if cam not in batch:
                raise KeyError(f"batch: missing camera {cam!r}")
            img = batch[cam].to(self.device, torch.float32)
            if img.dim() == 5:
                img = img[:, -1]
            if self.backbone is not None:
                with torch.set_grad_enabled(torch.is_grad_enabled() and not self.config.freeze_backbone):
                    feat = per_image(self.backbone, img) if self._rowwise else self.backbone(img)
                tokens.append(lin(enc, feat))
            elif self._rowwise and isinstance(enc, SmallCNN):
                tokens.append(rowwise(enc.proj, per_image(enc.pooled, img)))
            else:
                tokens.append(enc(img))
        tokens.append(self.task_emb(self._task_ids(batch, b)))
        tokens.append(self.indicator_emb(indicator))
        return torch.stack(tokens, dim=1) + self.ctx_pos

    def velocity(self, x_t: torch.Tensor, t_tok: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """Predicted velocity `[B, H, A]` for noisy actions `x_t` at per-action times `t_tok [B, H]`."""
        if self.config.expert == "mlp":
            return self.mlp_expert(x_t, t_tok, context.flatten(1), per_row=self._rowwise)
        b, h, a_dim = x_t.shape
        p = self.config.patch
        lin = rowwise if self._rowwise and not hasattr(self, "expert") else (lambda m, x: m(x))
        t_patch = t_tok.reshape(b, h // p, p)
        a = lin(self.action_in, x_t.reshape(b, h // p, p * a_dim))
        te = time_embedding(t_patch.mean(-1), a.shape[-1]).to(a.dtype)
        tok = lin(self.action_time_mlp, torch.cat([a, te], dim=-1)) + self.action_pos[: h // p]
        if self.patch_time_in is not None:
            tok = tok + lin(self.patch_time_in, t_patch.to(tok.dtype))
        if self.ctx_to_actions is not None:
            flat = context.flatten(1).to(tok.dtype)
            tok = tok + (rowwise(self.ctx_to_actions, flat) if self._rowwise else self.ctx_to_actions(flat))[:, None]
        out = torch.cat([context.to(tok.dtype), tok], dim=1)
        if hasattr(self, "expert"):
            out = self.expert(out)
        else:
            for block in self.blocks:
                out = block(out, per_row=self._rowwise)
        y = lin(self.action_out, self.out_norm(out[:, context.shape[1]:])).reshape(b, h, -1)
        return gated_velocity(y, x_t) if self.config.input_skip else y

    # ------------------------------------------------------------------ action space
    def actions_to_model(self, actions: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Raw absolute actions `[B, H, A]` -> normalised (delta) model space."""
        a = actions.to(self.device, torch.float32)
        if self.config.action_mode == "delta":
            a = a - self.delta_mask * state[:, None, : self.config.action_dim]
        return self.action_norm.normalize(a)

    def actions_from_model(self, x: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        a = self.action_norm.unnormalize(x.float())
        if self.config.action_mode == "delta":
            a = a + self.delta_mask * state[:, None, : self.config.action_dim]
        return a

    def sample_time(self, batch_size: int) -> torch.Tensor:
        """Flow time ~ Beta(α, β) scaled into [time_min, time_max] (π0: Beta(1.5, 1) in [0.001, 1])."""
        cfg = self.config
        u = torch.distributions.Beta(cfg.time_beta_alpha, cfg.time_beta_beta).sample((batch_size,))
        return (u * (cfg.time_max - cfg.time_min) + cfg.time_min).to(self.device)

    # ------------------------------------------------------------------ training
    def compute_loss(self, batch: Mapping[str, Any], *, noise: torch.Tensor | None = None,
                     time: torch.Tensor | None = None) -> torch.Tensor:
        """Flow-matching MSE on a ChunkDataset batch (raw values; padded actions excluded).

        In training mode the indicator is dropped to "none" with `indicator_dropout` and, with
        `train_rtc_max_delay > 0`, the first d ~ U{0..max} actions are given clean (time 0)
        and excluded from the loss (training-time RTC).
        """
        cfg = self.config
        state = self._state(batch)
        if ACTION_KEY not in batch:
            raise KeyError(f"batch: missing {ACTION_KEY!r}")
        actions = batch[ACTION_KEY]
        b, h = actions.shape[0], actions.shape[1]
        if h != cfg.chunk_length or actions.shape[-1] != cfg.action_dim:
            raise ValueError(f"batch 'action': expected [B, {cfg.chunk_length}, {cfg.action_dim}], got "
                             f"{tuple(actions.shape)}")
        target = self.actions_to_model(actions, state)
        ind = self.indicator_ids(batch, b)
        if self.training and cfg.advantage_conditioned and cfg.indicator_dropout > 0:
            drop = torch.rand(b, device=self.device) < cfg.indicator_dropout
            ind = torch.where(drop, torch.zeros_like(ind), ind)
        context = self.encode_context(batch, ind)
        if noise is None:
            noise = torch.randn_like(target)
        noise = noise.to(target)
        if time is None:
            time = self.sample_time(b)
        t_tok = time.to(target).reshape(b, 1).expand(b, h)
        valid = torch.ones(b, h, dtype=torch.bool, device=self.device)
        if ACTION_PAD_KEY in batch:
            valid = ~batch[ACTION_PAD_KEY].to(self.device).bool().reshape(b, h)
        if self.training and cfg.train_rtc_max_delay > 0:
            delay = torch.randint(0, cfg.train_rtc_max_delay + 1, (b,), device=self.device)
            prefix = torch.arange(h, device=self.device)[None] < delay[:, None]
            t_tok = torch.where(prefix, torch.zeros_like(t_tok), t_tok)
            valid = valid & ~prefix
        x_t = t_tok[..., None] * noise + (1 - t_tok[..., None]) * target
        v = self.velocity(x_t, t_tok, context)
        err = (v.float() - (noise - target)).pow(2).mean(dim=-1)
        w = valid.float()
        return (err * w).sum() / w.sum().clamp_min(1.0)

    def forward(self, batch: Mapping[str, Any]) -> torch.Tensor:  # so DDP wrappers see a forward
        return self.compute_loss(batch)

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def sample(self, batch: Mapping[str, Any], *, noise: torch.Tensor | None = None,
               num_steps: int | None = None, indicator: str | None = None, cfg_scale: float | None = None,
               prefix: torch.Tensor | np.ndarray | None = None, delay: int = 0, rtc: str = "auto",
               max_guidance: float | None = None, schedule: str | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Sample raw action chunks `[B, H, A]` (see `_sample`); a row's chunk is the same at every
        batch size (2-D linears run per row, see `rowwise`; image encoders per image, `per_image`)."""
        self._rowwise = True
        try:
            return self._sample(batch, noise=noise, num_steps=num_steps, indicator=indicator, cfg_scale=cfg_scale,
                                prefix=prefix, delay=delay, rtc=rtc, max_guidance=max_guidance, schedule=schedule,
                                generator=generator)
        finally:
            self._rowwise = False

    def _sample(self, batch: Mapping[str, Any], *, noise: torch.Tensor | None = None,
               num_steps: int | None = None, indicator: str | None = None, cfg_scale: float | None = None,
               prefix: torch.Tensor | np.ndarray | None = None, delay: int = 0, rtc: str = "auto",
               max_guidance: float | None = None, schedule: str | None = None,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """Sample raw action chunks `[B, H, A]` with Euler steps from t=1 (noise) to t=0.

        indicator: "positive" | "negative" | None (None: whatever the batch says, else "none").
        cfg_scale: None = plain conditioning; a float β = classifier-free guidance
          v_none + β (v_indicator − v_none) (β = 1 equals plain conditioning).
        prefix `[P, A]` or `[B, P, A]` (raw actions, aligned with the chunk start) and `delay`:
          rtc="guidance" — RTC guided inpainting with the soft mask and clipped weight (VJP);
          rtc="training" — training-time RTC: the first `delay` actions are held clean;
          rtc="auto" — "training" when the model was trained for it and delay fits, else "guidance";
          rtc="none" — ignore the prefix.
        """
        cfg = self.config
        state = self._state(batch)
        b, h, a_dim = state.shape[0], cfg.chunk_length, cfg.action_dim
        steps = int(num_steps or cfg.num_steps)
        if steps < 1:
            raise ValueError(f"num_steps must be >= 1, got {steps}")
        if indicator is not None and indicator not in INDICATOR_IDS:
            raise ValueError(f"indicator: expected 'positive', 'negative' or None, got {indicator!r}")
        if indicator is None:
            ind = self.indicator_ids(batch, b)
        else:
            ind = torch.full((b,), INDICATOR_IDS[indicator] if cfg.advantage_conditioned else 0,
                             dtype=torch.long, device=self.device)
        if cfg_scale is not None:
            ctx = torch.cat([self.encode_context(batch, ind), self.encode_context(batch, torch.zeros_like(ind))])
        else:
            ctx = self.encode_context(batch, ind)

        if noise is None:
            noise = torch.randn((b, h, a_dim), generator=generator, dtype=torch.float32,
                                device="cpu" if generator is None else generator.device).to(self.device)
        x = noise.to(self.device, torch.float32).clone()
        if x.shape != (b, h, a_dim):
            raise ValueError(f"noise: expected shape {(b, h, a_dim)}, got {tuple(x.shape)}")

        mode, y, w_tok, hard = "none", None, None, 0
        if prefix is not None and rtc != "none":
            p = torch.as_tensor(prefix, dtype=torch.float32, device=self.device)
            if p.dim() == 2:
                p = p[None].expand(b, -1, -1)
            if p.dim() != 3 or p.shape[0] != b or p.shape[-1] != a_dim:
                raise ValueError(f"prefix: expected [P, {a_dim}] or [{b}, P, {a_dim}], got {tuple(p.shape)}")
            plen = min(p.shape[1], h)
            delay = int(max(0, min(delay, plen)))
            y_full = torch.zeros(b, h, a_dim, device=self.device)
            y_full[:, :plen] = p[:, :plen]
            y = self.actions_to_model(y_full, state)
            if rtc == "auto":
                rtc = "training" if (cfg.train_rtc_max_delay > 0 and 0 < delay <= cfg.train_rtc_max_delay) \
                    else "guidance"
            if rtc not in ("guidance", "training"):
                raise ValueError(f"rtc: expected 'auto', 'guidance', 'training' or 'none', got {rtc!r}")
            mode = rtc
            if mode == "training":
                hard = delay
            else:
                w_tok = prefix_weights(h, plen, delay, schedule or cfg.rtc_schedule).to(self.device)
            raw_prefix = p[:, :delay]

        beta = float(cfg.rtc_max_guidance if max_guidance is None else max_guidance)
        dt = -1.0 / steps

        def vel(x_in: torch.Tensor, t: float) -> torch.Tensor:
            t_tok = torch.full((b, h), t, device=self.device)
            if hard:
                t_tok[:, :hard] = 0.0
            if cfg_scale is None:
                return self.velocity(x_in, t_tok, ctx)
            v2 = self.velocity(torch.cat([x_in, x_in]), torch.cat([t_tok, t_tok]), ctx)
            v_c, v_u = v2[:b], v2[b:]
            return v_u + cfg_scale * (v_c - v_u)

        for k in range(steps):
            t = 1.0 - k / steps
            if hard:
                x[:, :hard] = y[:, :hard]  # type: ignore[index]
            if mode == "guidance":
                with torch.enable_grad():
                    x_in = x.detach().requires_grad_(True)
                    v = vel(x_in, t)
                    x1 = x_in - t * v  # predicted clean actions
                    err = (y - x1) * w_tok[None, :, None]  # type: ignore[operator,index]
                    (g,) = torch.autograd.grad(x1, x_in, grad_outputs=err)
                v = v.detach() - guidance_weight(t, beta) * g
            else:
                v = vel(x, t)
            x = x + dt * v
        if hard:
            x[:, :hard] = y[:, :hard]  # type: ignore[index]
        out = self.actions_from_model(x, state)
        if hard:
            out[:, :hard] = raw_prefix  # the frozen actions are the prefix, exactly
        return out

    # ------------------------------------------------------------------ persistence
    def save_checkpoint(self, folder: Any, *, extra: dict[str, Any] | None = None) -> Any:
        """Write this model as a checkpoint folder (see `chi0.policy.checkpoint`)."""
        from chi0.policy.checkpoint import save_checkpoint  # cycle: checkpoint imports this module

        return save_checkpoint(self, folder, extra=extra)
