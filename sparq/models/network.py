"""The SPARQ network (SPEC 9, paper section "Scene Encoding"), top to bottom.

    scene inputs ──> encoders (MLP per step, PointNet per polyline) + spatial/temporal encodings
                 ──> scene blocks (axial: time, then elements | full: all element x time tokens)
                 ──> scene memory  [B, S, d]                        (once per scene)
    plan inputs  ──> plan encoder + encodings ──> plan blocks: self-attention over the plan's
                     time steps, cross-attention to the scene memory
                 ──> decoder: self-attention over each plan's latents, aggregation MLP
                 ──> head outputs [B, N, out_dim]

Plans never attend to each other: a plan's output depends on the scene, the monitor report
and that plan only, so the answer for a plan does not change with the batch of plans it is
evaluated with (training can subsample plans, the runtime can send any number). The scene is
encoded once per scene; plan queries of all N plans attend to the same memory.

Shapes: B scenes, E = 1 + A dynamic elements (ego, agents), H history steps, R polylines of P
points, N plans of T plan steps, d = ``d_model``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sparq.config import NonNegativeInt, PositiveInt, read_config, require, setting
from sparq.models.features import BASE_REWARD, BASE_ROBUSTNESS


@dataclass(frozen=True)
class NetSettings:
    """The ``model.net`` keys (conf/model/default.yaml)."""

    d_model: PositiveInt
    num_heads: PositiveInt
    mlp_ratio: PositiveInt
    dropout: float = setting(ge=0.0, lt=1.0)
    fourier_bands: PositiveInt

    def __post_init__(self) -> None:
        require(self.d_model % self.num_heads == 0, "num_heads", f"must divide d_model={self.d_model}, got {self.num_heads}")


@dataclass(frozen=True)
class BackboneSettings:
    """The ``model.backbone`` keys (conf/model/backbone/*.yaml)."""

    name: Literal["axial", "full"]
    scene_layers: NonNegativeInt
    plan_layers: NonNegativeInt
    decoder_layers: NonNegativeInt


@dataclass(frozen=True)
class NetConfig:
    """Network sizes (defaults: ``conf/model/default.yaml`` ``net`` and ``conf/model/backbone``)."""

    backbone: str  # "axial" (paper) or "full" (ablation)
    d_model: int
    num_heads: int
    mlp_ratio: int
    dropout: float
    fourier_bands: int  # frequencies of the spatial (x, y) encoding
    scene_layers: int
    plan_layers: int
    decoder_layers: int
    # input widths and token counts, from the feature config
    ego_dim: int
    agent_dim: int
    road_dim: int
    monitor_dim: int
    plan_dim: int
    history: int
    plan_steps: int
    # the planner's score at the end of every plan step (features.base_score = rules; 0: none)
    base_dim: int = 0
    base_robustness_scale: float = 10.0
    base_reward_offset: float = 128.0
    base_reward_scale: float = 128.0

    @classmethod
    def from_conf(cls, net: Mapping[str, Any], backbone: Mapping[str, Any], features: Any) -> NetConfig:
        """From ``model.net`` and ``model.backbone`` (see :func:`read_config`) and the input sizes
        of the feature config."""
        n = read_config(NetSettings, net, "model.net")
        b = read_config(BackboneSettings, backbone, "model.backbone")
        dims = features.dims
        return cls(**dataclasses.asdict(n), backbone=b.name, scene_layers=b.scene_layers, plan_layers=b.plan_layers,
                   decoder_layers=b.decoder_layers, ego_dim=dims["ego"], agent_dim=dims["agents"],
                   road_dim=dims["road"], monitor_dim=dims["monitor"], plan_dim=dims["plans"],
                   history=features.history, plan_steps=features.plan_steps, base_dim=features.base_dim,
                   base_robustness_scale=features.base_robustness_scale,
                   base_reward_offset=features.base_reward_offset, base_reward_scale=features.base_reward_scale)


# ---- building blocks ----------------------------------------------------------------------
def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Linear(d_hidden, d_out))


class FourierEncoding(nn.Module):
    """Spatial encoding: sin/cos of (x, y) at octave frequencies, projected to ``d``."""

    def __init__(self, bands: int, d: int):
        super().__init__()
        self.register_buffer("freqs", (2.0 ** torch.arange(bands)) * math.pi, persistent=False)
        self.proj = nn.Linear(4 * bands + 2, d)

    def forward(self, xy: Tensor) -> Tensor:
        z = xy[..., None] * self.freqs  # [..., 2, bands]
        z = torch.cat([xy, z.sin().flatten(-2), z.cos().flatten(-2)], dim=-1)
        return self.proj(z)


class AttentionBlock(nn.Module):
    """Pre-norm attention (self- or, with ``cross``, cross-attention) and an MLP, both residual.

    ``key_mask [*, S]`` (True = attend). Queries whose keys are all masked (padding rows)
    attend to everything instead of producing NaN; their outputs are never used as keys.
    """

    def __init__(self, d: int, heads: int, mlp_ratio: int, dropout: float, cross: bool = False):
        super().__init__()
        self.heads = heads
        self.norm_q, self.norm_mlp = nn.LayerNorm(d), nn.LayerNorm(d)
        self.norm_kv = nn.LayerNorm(d) if cross else None  # the context's own norm
        self.q, self.kv, self.out = nn.Linear(d, d), nn.Linear(d, 2 * d), nn.Linear(d, d)
        self.drop = nn.Dropout(dropout)  # on the attention output (dropout inside SDPA is slow on CPU)
        self.mlp = nn.Sequential(mlp(d, mlp_ratio * d, d), nn.Dropout(dropout))

    def forward(self, x: Tensor, context: Tensor | None = None, key_mask: Tensor | None = None) -> Tensor:
        xq = self.norm_q(x)
        kv_in = xq if context is None else self.norm_kv(context)
        q = self.q(xq)
        k, v = self.kv(kv_in).chunk(2, dim=-1)
        split = lambda t: t.unflatten(-1, (self.heads, -1)).transpose(-3, -2)  # noqa: E731  [*, h, L, dh]
        mask = None
        if key_mask is not None:
            key_mask = key_mask | ~key_mask.any(dim=-1, keepdim=True)
            mask = key_mask[..., None, None, :]  # [*, 1, 1, S]
        a = F.scaled_dot_product_attention(split(q), split(k), split(v), attn_mask=mask)
        x = x + self.drop(self.out(a.transpose(-3, -2).flatten(-2)))
        return x + self.mlp(self.norm_mlp(x))


# ---- scene encoder ------------------------------------------------------------------------
@dataclass
class SceneMemory:
    """What the plans attend to: ``tokens [B, S, d]`` and ``mask [B, S]``."""

    tokens: Tensor
    mask: Tensor


class SceneEncoder(nn.Module):
    """Ego, agents, road graph and monitor -> scene memory. Runs once per scene."""

    KINDS = ("ego", "agent", "road", "monitor")

    def __init__(self, cfg: NetConfig):
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.ego_mlp = mlp(cfg.ego_dim, d, d)
        self.agent_mlp = mlp(cfg.agent_dim, d, d)
        self.point_mlp = mlp(cfg.road_dim, d, d)  # PointNet: shared per-point MLP ...
        self.polyline_mlp = mlp(d, d, d)  # ... max-pool over points, then this MLP
        self.monitor_mlp = mlp(cfg.monitor_dim, d, d)
        self.spatial = FourierEncoding(cfg.fourier_bands, d)
        self.time = nn.Parameter(torch.zeros(cfg.history, d))  # temporal encoding of history steps
        self.kind = nn.Parameter(torch.zeros(len(self.KINDS), d))
        nn.init.normal_(self.time, std=0.02)
        nn.init.normal_(self.kind, std=0.02)
        blk = lambda cross=False: AttentionBlock(d, cfg.num_heads, cfg.mlp_ratio, cfg.dropout, cross)  # noqa: E731
        if cfg.backbone == "axial":
            self.time_blocks = nn.ModuleList(blk() for _ in range(cfg.scene_layers))
            self.element_blocks = nn.ModuleList(blk(cross=True) for _ in range(cfg.scene_layers))
            self.static_blocks = nn.ModuleList(blk(cross=True) for _ in range(cfg.scene_layers))
        else:
            self.full_blocks = nn.ModuleList(blk() for _ in range(cfg.scene_layers))
        self.norm = nn.LayerNorm(d)

    def embed(self, batch: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Token embeddings: dynamic ``[B, E, H, d]`` (+ mask) and static ``[B, R + 1, d]`` (+ mask)."""
        ego, agents = batch["ego"][:, None], batch["agents"]  # [B, 1, H, F], [B, A, H, F]
        dyn = torch.cat([self.ego_mlp(ego) + self.kind[0], self.agent_mlp(agents) + self.kind[1]], dim=1)
        dyn_xy = torch.cat([ego[..., :2], agents[..., :2]], dim=1)
        dyn = dyn + self.spatial(dyn_xy) + self.time
        dyn_mask = torch.cat([batch["ego_mask"][:, None], batch["agents_mask"]], dim=1)
        # Road graph: PointNet per polyline, positioned at the mean of its points.
        road, pmask = batch["road"], batch["road_mask"]  # [B, R, P, F], [B, R, P]
        pts = self.point_mlp(road).masked_fill(~pmask[..., None], float("-inf"))
        poly_mask = pmask.any(dim=-1)
        poly = self.polyline_mlp(pts.amax(dim=2).masked_fill(~poly_mask[..., None], 0.0))
        n = pmask.sum(-1, keepdim=True).clamp(min=1)
        centre = (road[..., :2] * pmask[..., None]).sum(2) / n
        poly = poly + self.spatial(centre) + self.kind[2]
        mon = batch["monitor"][:, None]  # [B, 1, F]; valid = 0 ("no report") is a token too
        mon = self.monitor_mlp(mon) + self.spatial(mon[..., :2]) + self.kind[3]
        static = torch.cat([poly, mon], dim=1)
        static_mask = torch.cat([poly_mask, torch.ones_like(poly_mask[:, :1])], dim=1)
        return dyn, dyn_mask, static, static_mask

    def forward(self, batch: Mapping[str, Tensor]) -> SceneMemory:
        dyn, dyn_mask, static, static_mask = self.embed(batch)
        B, E, H, d = dyn.shape
        if self.cfg.backbone == "axial":
            for time_blk, elem_blk, static_blk in zip(self.time_blocks, self.element_blocks, self.static_blocks):
                # 1. each element attends over its own history
                dyn = time_blk(dyn.reshape(B * E, H, d), key_mask=dyn_mask.reshape(B * E, H)).reshape(B, E, H, d)
                # 2. at each time step, elements attend to each other and to the static tokens
                per_t = dyn.transpose(1, 2).reshape(B * H, E, d)
                per_t_mask = dyn_mask.transpose(1, 2).reshape(B * H, E)
                ctx = torch.cat([per_t, static.repeat_interleave(H, dim=0)], dim=1)
                ctx_mask = torch.cat([per_t_mask, static_mask.repeat_interleave(H, dim=0)], dim=1)
                dyn = elem_blk(per_t, ctx, ctx_mask).reshape(B, H, E, d).transpose(1, 2)
                # 3. static tokens attend to the elements at t0 and to each other
                ctx = torch.cat([dyn[:, :, -1], static], dim=1)
                ctx_mask = torch.cat([dyn_mask.any(-1), static_mask], dim=1)
                static = static_blk(static, ctx, ctx_mask)
            tokens = torch.cat([dyn[:, :, -1], static], dim=1)  # one token per element (at t0)
            mask = torch.cat([dyn_mask.any(-1), static_mask], dim=1)
        else:
            tokens = torch.cat([dyn.reshape(B, E * H, d), static], dim=1)  # every element x time
            mask = torch.cat([dyn_mask.reshape(B, E * H), static_mask], dim=1)
            for blk in self.full_blocks:
                tokens = blk(tokens, key_mask=mask)
        return SceneMemory(self.norm(tokens), mask)


# ---- plans and decoder --------------------------------------------------------------------
class PlanEncoder(nn.Module):
    """Plan steps -> latents ``[B, N, T, d]`` refined against the scene memory."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        d = cfg.d_model
        self.step_mlp = mlp(cfg.plan_dim, d, d)
        self.spatial = FourierEncoding(cfg.fourier_bands, d)
        self.time = nn.Parameter(torch.zeros(cfg.plan_steps, d))
        nn.init.normal_(self.time, std=0.02)
        blk = lambda cross=False: AttentionBlock(d, cfg.num_heads, cfg.mlp_ratio, cfg.dropout, cross)  # noqa: E731
        self.self_blocks = nn.ModuleList(blk() for _ in range(cfg.plan_layers))
        self.cross_blocks = nn.ModuleList(blk(cross=True) for _ in range(cfg.plan_layers))

    def forward(self, plans: Tensor, memory: SceneMemory) -> Tensor:
        B, N, T, _ = plans.shape
        x = self.step_mlp(plans) + self.spatial(plans[..., :2]) + self.time
        d = x.shape[-1]
        for self_blk, cross_blk in zip(self.self_blocks, self.cross_blocks):
            x = self_blk(x.reshape(B * N, T, d)).reshape(B, N * T, d)  # over the plan's own steps
            x = cross_blk(x, memory.tokens, memory.mask).reshape(B, N, T, d)  # to the scene
        return x


class Decoder(nn.Module):
    """Self-attention over each plan's latents, then the aggregation MLP -> ``[B, N, out_dim]``.
    The planner's score of the plan (``base [B, N, base_dim]``, when the inputs carry it) joins
    the aggregation MLP's input directly."""

    def __init__(self, cfg: NetConfig, out_dim: int):
        super().__init__()
        d = cfg.d_model
        self.blocks = nn.ModuleList(AttentionBlock(d, cfg.num_heads, cfg.mlp_ratio, cfg.dropout)
                                    for _ in range(cfg.decoder_layers))
        self.norm = nn.LayerNorm(d)
        self.aggregate = mlp(cfg.plan_steps * d + cfg.base_dim, d, out_dim)

    def forward(self, x: Tensor, base: Tensor | None = None) -> Tensor:
        B, N, T, d = x.shape
        x = x.reshape(B * N, T, d)
        for blk in self.blocks:
            x = blk(x)
        z = self.norm(x).reshape(B, N, T * d)
        if base is not None:
            z = torch.cat([z, base], dim=-1)
        return self.aggregate(z)


class SparqNet(nn.Module):
    """Scene + monitor report + N plans -> per-plan outputs ``[B, N, out_dim]``."""

    def __init__(self, cfg: NetConfig, out_dim: int):
        super().__init__()
        self.cfg = cfg
        self.scene_encoder = SceneEncoder(cfg)
        self.plan_encoder = PlanEncoder(cfg)
        self.decoder = Decoder(cfg, out_dim)
        if cfg.base_dim:  # undoes the normalisation of the planner's score (base_score)
            scale, shift = torch.ones(cfg.base_dim), torch.zeros(cfg.base_dim)
            scale[BASE_ROBUSTNESS] = cfg.base_robustness_scale
            scale[BASE_REWARD], shift[BASE_REWARD] = cfg.base_reward_scale, cfg.base_reward_offset
            self.register_buffer("base_scale", scale, persistent=False)
            self.register_buffer("base_shift", shift, persistent=False)

    def forward(self, batch: Mapping[str, Tensor]) -> Tensor:
        memory = self.scene_encoder(batch)  # once per scene
        plans = batch["plans"]
        base = plans[:, :, 0, plans.shape[-1] - self.cfg.base_dim:] if self.cfg.base_dim else None
        return self.decoder(self.plan_encoder(plans, memory), base)

    def base_score(self, plans: Tensor) -> Tensor | None:
        """The planner's score of every plan ``[B, N, base_dim]`` in its own units (robustness in
        m, reward in points; ``sparq.models.features.BASE_FEATURES``), read back from the plan
        inputs; None when the inputs do not carry it."""
        if not self.cfg.base_dim:
            return None
        b = plans[:, :, 0, plans.shape[-1] - self.cfg.base_dim:]
        return b * self.base_scale + self.base_shift
