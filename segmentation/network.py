"""The trajectory classifier: m^k = Sigmoid(Φ(F_traj^k ‖ Φ_sem(F_sem^k))).

- Φ_sem (OANet-style aggregation): the tracks' semantic features are soft-assigned to M clusters
  (differentiable pooling), the clusters interact (an MLP across clusters and a per-cluster MLP,
  as in OANet's order-aware filtering), and the result is unpooled back to the tracks through a
  second soft assignment, added to the tracks' own features.
- A Transformer encoder mixes along time within each track (self-attention over its frames) and
  across tracks through pooled cluster tokens (tracks are pooled into M tokens, the tokens attend
  to each other, every track token attends to them): the cost is linear in the number of tracks.
- The decoder Φ pools each track over time and applies cross-track aggregation layers, then a
  linear head gives one logit per track.

Switches for the paper's ablations: ``use_camera`` / ``use_geometry`` zero the camera and
geometric-residual channels, ``use_aggregation`` replaces Φ_sem by a plain per-track MLP.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from segmentation.features import CH, CHANNEL_GROUPS, CHANNELS


@dataclass
class NetworkConfig:
    dim: int = 128  # token width
    heads: int = 4
    clusters: int = 32  # pooled tokens for cross-track mixing and for Φ_sem
    sem_dim: int = 64  # width of Φ_sem
    enc_layers: int = 2
    dec_layers: int = 2
    sem_components: int = 16  # must match FeatureConfig.sem_components
    dropout: float = 0.0
    use_camera: bool = True
    use_geometry: bool = True
    use_aggregation: bool = True


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.GELU(), nn.Linear(hidden, cout))


def _masked_softmax_pool(
    logits: torch.Tensor, x: torch.Tensor, mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """logits [B, K, M], x [B, K, D], mask [B, K] -> pooled [B, M, D], assignment [B, K, M]."""
    a = logits.softmax(-1) * mask[..., None]
    pooled = torch.einsum("bkm,bkd->bmd", a, x) / (a.sum(1)[..., None] + 1e-6)
    return pooled, a


class SemanticAggregation(nn.Module):
    """Φ_sem: diff-pool tracks into clusters, let clusters interact, unpool back (OANet-style)."""

    def __init__(self, cin: int, dim: int, clusters: int):
        super().__init__()
        self.embed = _mlp(cin, dim, dim)
        self.pool = nn.Linear(dim, clusters)
        self.unpool = nn.Linear(dim, clusters)
        self.norm_c = nn.LayerNorm(dim)
        self.across = nn.Sequential(
            nn.Linear(clusters, clusters), nn.GELU(), nn.Linear(clusters, clusters)
        )
        self.within = _mlp(dim, 2 * dim, dim)
        self.out = nn.LayerNorm(dim)

    def forward(self, sem: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """sem [B, K, S], mask [B, K] bool -> [B, K, dim]."""
        h = self.embed(sem)
        m = mask.to(h.dtype)
        z, _ = _masked_softmax_pool(self.pool(h), h, m)  # [B, M, D]
        z = self.norm_c(z)
        z = z + self.across(z.transpose(1, 2)).transpose(1, 2)  # interaction among clusters
        z = z + self.within(z)
        up = self.unpool(h).softmax(-1)  # [B, K, M]
        return self.out(h + torch.einsum("bkm,bmd->bkd", up, z))


class ClusterMixing(nn.Module):
    """Cross-track mixing through M pooled tokens (linear in the number of tracks)."""

    def __init__(self, dim: int, heads: int, clusters: int, dropout: float):
        super().__init__()
        self.assign = nn.Linear(dim, clusters)
        self.norm_q = nn.LayerNorm(dim)
        self.norm_c = nn.LayerNorm(dim)
        self.self_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)

    def forward(
        self, tokens: torch.Tensor, summary: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """tokens [B, L, D] queries; summary [B, K, D] track summaries; mask [B, K] -> update
        [B, L, D]."""
        s = self.norm_c(summary)
        c, _ = _masked_softmax_pool(self.assign(s), s, mask.to(s.dtype))  # [B, M, D]
        c = c + self.self_attn(c, c, c, need_weights=False)[0]
        q = self.norm_q(tokens)
        return self.cross_attn(q, c, c, need_weights=False)[0]


class EncoderLayer(nn.Module):
    def __init__(self, dim: int, heads: int, clusters: int, dropout: float):
        super().__init__()
        self.norm_t = nn.LayerNorm(dim)
        self.time_attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)
        self.mix = ClusterMixing(dim, heads, clusters, dropout)
        self.norm_f = nn.LayerNorm(dim)
        self.ffn = _mlp(dim, 4 * dim, dim)

    def forward(self, x: torch.Tensor, vis: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """x [B, K, T, D], vis [B, K, T] bool, mask [B, K] bool -> [B, K, T, D]."""
        b, k, t, d = x.shape
        xt = x.reshape(b * k, t, d)
        kpm = ~vis.reshape(b * k, t)
        kpm = kpm & kpm.sum(-1, keepdim=True).lt(
            t
        )  # padding tracks: attend to everything (ignored later)
        h = self.norm_t(xt)
        xt = xt + self.time_attn(h, h, h, key_padding_mask=kpm, need_weights=False)[0]
        x = xt.reshape(b, k, t, d)
        w = vis.to(x.dtype)[..., None]
        summary = (x * w).sum(2) / w.sum(2).clamp_min(1.0)  # [B, K, D]
        x = x + self.mix(x.reshape(b, k * t, d), summary, mask).reshape(b, k, t, d)
        return x + self.ffn(self.norm_f(x))


class DecoderLayer(nn.Module):
    def __init__(self, dim: int, heads: int, clusters: int, dropout: float):
        super().__init__()
        self.mix = ClusterMixing(dim, heads, clusters, dropout)
        self.norm_f = nn.LayerNorm(dim)
        self.ffn = _mlp(dim, 4 * dim, dim)

    def forward(self, y: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """y [B, K, D] track tokens -> [B, K, D]."""
        y = y + self.mix(y, y, mask)
        return y + self.ffn(self.norm_f(y))


class TrajectoryClassifier(nn.Module):
    def __init__(self, cfg: NetworkConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or NetworkConfig()
        c = len(CHANNELS)
        keep = torch.ones(c)
        if not cfg.use_camera:
            keep[[CH[n] for n in CHANNEL_GROUPS["camera"]]] = 0
        if not cfg.use_geometry:
            keep[[CH[n] for n in CHANNEL_GROUPS["geometry"]]] = 0
        self.register_buffer("channel_keep", keep, persistent=False)
        self.traj_in = _mlp(c, cfg.dim, cfg.dim)
        if cfg.use_aggregation:
            self.sem = SemanticAggregation(cfg.sem_components, cfg.sem_dim, cfg.clusters)
        else:
            self.sem = nn.Sequential(
                _mlp(cfg.sem_components, cfg.sem_dim, cfg.sem_dim), nn.LayerNorm(cfg.sem_dim)
            )
        self.fuse = nn.Linear(cfg.dim + cfg.sem_dim, cfg.dim)
        self.encoder = nn.ModuleList(
            EncoderLayer(cfg.dim, cfg.heads, cfg.clusters, cfg.dropout)
            for _ in range(cfg.enc_layers)
        )
        self.pool_norm = nn.LayerNorm(2 * cfg.dim)
        self.pool_proj = nn.Linear(2 * cfg.dim, cfg.dim)
        self.decoder = nn.ModuleList(
            DecoderLayer(cfg.dim, cfg.heads, cfg.clusters, cfg.dropout)
            for _ in range(cfg.dec_layers)
        )
        self.head = nn.Sequential(nn.LayerNorm(cfg.dim), nn.Linear(cfg.dim, 1))

    def forward(
        self,
        traj: torch.Tensor,  # [B, K, T, C]
        visible: torch.Tensor,  # [B, K, T] bool
        sem: torch.Tensor,  # [B, K, S]
        mask: torch.Tensor | None = None,  # [B, K] bool, False = padding
    ) -> torch.Tensor:
        """Logits [B, K] that each track is dynamic."""
        b, k, t, c = traj.shape
        if (
            c != len(CHANNELS)
            or visible.shape != (b, k, t)
            or sem.shape[:2] != (b, k)
            or sem.shape[2] != self.cfg.sem_components
        ):
            raise ValueError(
                f"TrajectoryClassifier: traj {tuple(traj.shape)} "
                f"must be [B, K, T, {len(CHANNELS)}], visible [B, K, T], "
                f"sem [B, K, {self.cfg.sem_components}]; "
                f"got visible {tuple(visible.shape)}, sem {tuple(sem.shape)}"
            )
        if mask is None:
            mask = visible.any(-1)
        visible = visible & mask[..., None]
        x = self.traj_in(traj * self.channel_keep)
        s = self.sem(sem, mask) if self.cfg.use_aggregation else self.sem(sem)
        x = self.fuse(torch.cat([x, s[:, :, None].expand(b, k, t, s.shape[-1])], -1))
        for layer in self.encoder:
            x = layer(x, visible, mask)
        w = visible.to(x.dtype)[..., None]
        mean = (x * w).sum(2) / w.sum(2).clamp_min(1.0)
        mx = x.masked_fill(~visible[..., None], float("-inf")).amax(2)
        mx = torch.where(torch.isfinite(mx), mx, torch.zeros_like(mx))
        y = self.pool_proj(self.pool_norm(torch.cat([mean, mx], -1)))
        for layer in self.decoder:
            y = layer(y, mask)
        return self.head(y)[..., 0]


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
