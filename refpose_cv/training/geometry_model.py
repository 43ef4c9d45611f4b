"""The geometry estimation network f(I_q, I_r, G_r^pos) -> G_q^pos, mask (paper Sec. 3.2), in torch.

Layout (crop side S = 64 by default, see :data:`refpose_cv.refine_views.NET_SIZE`):

- an image encoder shared by I_q and I_r (three stride-2 stages: 1/2, 1/4, 1/8) and a geometry
  encoder of G_r^pos with the same stages;
- at every stage, **correlation-volume-guided attention**: the correlation of query features (Q) with
  reference features (K) over all reference positions, softmaxed, weighs the reference's geometry
  features (V); the attended geometry is fused with the query's features;
- the fused stages are carried down to 1/8 and merged; a **geo head** predicts G_q^pos and a mask logit
  at 1/8, and a **mask head** predicts RAFT's up-mask (9 x 8 x 8 weights per cell) for **convex
  upsampling** to full resolution. Both are predicted as corrections of the reference (G_r^pos and its
  mask), starting at zero: with the little training a CPU affords, the network then never does worse
  than keeping the current pose.

**Warp mode** (``warp=True``, added after the 220-step nets learned nothing): the geo head also predicts a
2D flow from each query pixel to the reference at 1/8; it is convex-upsampled like RAFT's flow, and the
output is G_r^pos and the reference mask *sampled along that flow* plus the predicted correction. Each
attention level also hands on its soft-argmax flow (the attention-weighted reference position minus the
query position), and every level gets a local correlation volume (:func:`local_correlation`, radius 3 at
1/2 and 1/4, 2 at 1/8). Zero flow and zero correction are still "return the reference", but the network now
only has to learn a smooth 2-channel field to move it, and the flow gets its own supervision
(:func:`flow_targets`).

Ablations (paper Table 5): ``no_pe`` (raw normalised coordinates in and out instead of G^pos),
``bilinear`` (bilinear instead of convex upsampling), ``no_cg`` (plain self-attention on the fused
query / reference / geometry features instead of correlation-guided attention).
"""

from __future__ import annotations

import math

import numpy as np

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["ABLATIONS", "GeometryNet", "posenc_torch", "convex_upsample_torch", "geometry_loss", "warp_by_flow",
           "flow_targets", "local_correlation"]

ABLATIONS = ("none", "no_pe", "bilinear", "no_cg")
_UP = 8


def posenc_torch(u: torch.Tensor, n_freq: int = 5) -> torch.Tensor:
    """(B, 3, H, W) normalised coordinates -> (B, 6 n_freq, H, W); same channels as :func:`refpose_cv.posenc.posenc`."""
    parts = []
    for f in range(n_freq):
        a = u * ((2.0 ** f) * math.pi / 2.0)
        parts += [torch.sin(a), torch.cos(a)]
    return torch.cat(parts, dim=1)


def convex_upsample_torch(x: torch.Tensor, up_mask: torch.Tensor, factor: int = _UP) -> torch.Tensor:
    """RAFT's convex upsampling: (B, C, h, w), (B, 9 r^2, h, w) -> (B, C, r h, r w).

    The 3 x 3 neighbourhoods are gathered by slicing a zero-padded map (exports to any ONNX opset).
    """
    B, C, h, w = x.shape
    r = factor
    m = torch.softmax(up_mask.view(B, 9, r, r, h, w), dim=1)
    p = F.pad(x, (1, 1, 1, 1))
    nb = torch.stack([p[:, :, dy:dy + h, dx:dx + w] for dy in range(3) for dx in range(3)], dim=2)  # B C 9 h w
    out = torch.einsum("bkijyx,bckyx->bcyixj", m, nb)
    return out.reshape(B, C, h * r, w * r)


def _conv(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _Pyramid(nn.Module):
    """Three stride-2 stages: features at 1/2, 1/4, 1/8."""

    def __init__(self, cin, widths):
        super().__init__()
        stages, c = [], cin
        for w in widths:
            stages.append(nn.Sequential(_conv(c, w, 2), _conv(w, w)))
            c = w
        self.stages = nn.ModuleList(stages)

    def forward(self, x):
        out = []
        for s in self.stages:
            x = s(x)
            out.append(x)
        return out


class _CGAttention(nn.Module):
    """softmax(Q_q . K_r / sqrt(d)) weighs V from G_r^pos features (``guided``), or plain self-attention."""

    def __init__(self, c_img, c_geo, d, guided: bool, stride: int = 8, flow_out: bool = False):
        super().__init__()
        self.guided, self.stride, self.flow_out = guided, stride, flow_out
        if guided:
            self.q, self.k = nn.Conv2d(c_img, d, 1), nn.Conv2d(c_img, d, 1)
            self.v = nn.Conv2d(c_geo, c_geo, 1)
        else:
            self.fuse = nn.Conv2d(2 * c_img + c_geo, c_geo, 1)
            self.q, self.k, self.v = nn.Conv2d(c_geo, d, 1), nn.Conv2d(c_geo, d, 1), nn.Conv2d(c_geo, c_geo, 1)
        self.scale = 1.0 / math.sqrt(d)

    def forward(self, fq, fr, fg):
        B, _, h, w = fq.shape
        if self.guided:
            q, k, v = self.q(fq), self.k(fr), self.v(fg)
        else:
            z = self.fuse(torch.cat([fq, fr, fg], 1))
            q, k, v = self.q(z), self.k(z), self.v(z)
        corr = torch.einsum("bdn,bdm->bnm", q.flatten(2), k.flatten(2)) * self.scale  # the correlation volume
        att = torch.softmax(corr, dim=2)
        out = torch.einsum("bnm,bcm->bcn", att, v.flatten(2)).view(B, -1, h, w)
        if not self.flow_out:
            return out
        # Soft-argmax flow: expected reference position of each query cell minus its own, in units of 8 px.
        pos = _cell_positions(h, w, self.stride, fq)  # (n, 2) full-resolution pixels
        flow = (torch.einsum("bnm,mk->bnk", att, pos) - pos).transpose(1, 2).reshape(B, 2, h, w)
        return torch.cat([out, flow / _UP], 1)


def _cell_positions(h, w, stride, like):
    ys = (torch.arange(h, dtype=like.dtype, device=like.device) + 0.5) * stride - 0.5
    xs = (torch.arange(w, dtype=like.dtype, device=like.device) + 0.5) * stride - 0.5
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx.flatten(), gy.flatten()], 1)


def local_correlation(fq: torch.Tensor, fr: torch.Tensor, radius: int) -> torch.Tensor:
    """Cosine similarity of each query feature with the reference's at offsets (dy, dx) in [-r, r]^2.

    (B, C, h, w) twice -> (B, (2 r + 1)^2, h, w), offsets row-major (dy outer); zero outside the map.
    """
    fq, fr = F.normalize(fq, dim=1), F.normalize(fr, dim=1)
    h, w, n = fq.shape[2], fq.shape[3], 2 * radius + 1
    p = F.pad(fr, (radius, radius, radius, radius))
    return torch.stack([(fq * p[:, :, dy:dy + h, dx:dx + w]).sum(1) for dy in range(n) for dx in range(n)], 1)


def warp_by_flow(x: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Sample (B, C, S, S) ``x`` at pixel + ``flow`` (B, 2, S, S; x then y, pixels), bilinear, zeros outside."""
    B, _, H, W = x.shape
    pos = _cell_positions(H, W, 1, x).view(H, W, 2)
    p = pos.unsqueeze(0) + flow.permute(0, 2, 3, 1)
    scale = torch.tensor([2.0 / W, 2.0 / H], dtype=x.dtype, device=x.device)
    grid = (p + 0.5) * scale - 1.0
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def flow_targets(q_u, q_visible, r_u, r_mask, max_dist: float = 0.06) -> tuple:
    """Query-to-reference flow from the coordinate maps: each visible query pixel goes to the reference
    pixel with the nearest object coordinates (normalised u, max distance ``max_dist``).

    (N, S, S, 3) float u maps and (N, S, S) bool masks -> flow (N, 2, S, S) float32 pixels (x, y) and
    valid (N, S, S) bool (visible in the query and matched within ``max_dist``).
    """
    N, S = q_u.shape[:2]
    pos = _cell_positions(S, S, 1, torch.zeros(1))  # (S*S, 2)
    flow, valid = torch.zeros(N, 2, S * S), torch.zeros(N, S * S, dtype=torch.bool)
    for i in range(N):
        qi = torch.from_numpy(np.flatnonzero(q_visible[i]))
        ri = torch.from_numpy(np.flatnonzero(r_mask[i]))
        if len(qi) == 0 or len(ri) == 0:
            continue
        qu = torch.as_tensor(q_u[i].reshape(-1, 3)[qi.numpy()], dtype=torch.float32)
        ru = torch.as_tensor(r_u[i].reshape(-1, 3)[ri.numpy()], dtype=torch.float32)
        dmin, j = torch.cdist(qu, ru).min(1)
        flow[i, :, qi] = (pos[ri[j]] - pos[qi]).T
        valid[i, qi] = dmin < max_dist
    return flow.view(N, 2, S, S), valid.view(N, S, S)


class GeometryNet(nn.Module):
    """f(I_q, I_r, G_r) -> (G_q code at full resolution, mask logit at full resolution).

    Inputs: ``query`` and ``reference`` (B, 4, S, S) image channels, ``ref_geometry`` (B, C + 1, S, S)
    (C = 30 with PE, 3 for ``no_pe``; last channel the reference mask). Outputs ``code`` (B, C, S, S)
    and ``mask_logit`` (B, 1, S, S). S must be a multiple of 8.
    """

    def __init__(self, ablation: str = "none", n_freq: int = 5, widths=(16, 32, 48), geo_widths=(16, 24, 32),
                 warp: bool = False):
        super().__init__()
        if ablation not in ABLATIONS:
            raise ValueError(f"ablation: expected one of {ABLATIONS}, got {ablation!r}")
        self.ablation, self.warp = ablation, warp
        extra = 2 if warp else 0
        # Warp mode: a local correlation volume (cosine similarity of query and reference features over a
        # (2 r + 1)^2 window of reference positions) at each level, as RAFT/PWC-Net give their flow decoders.
        self.corr_radius = (3, 3, 2) if warp else (0, 0, 0)
        corr = [(2 * r + 1) ** 2 if warp else 0 for r in self.corr_radius]
        self.code_channels = 3 if ablation == "no_pe" else 6 * n_freq
        self.image_enc = _Pyramid(4, widths)
        self.geo_enc = _Pyramid(self.code_channels + 1, geo_widths)
        # Attention at 1/4 and 1/8 only: at 1/2 the (S/2)^4 correlation volume costs more than the CPU budget.
        self.attn = nn.ModuleList(_CGAttention(wi, wg, 16, ablation != "no_cg", stride, warp)
                                  for wi, wg, stride in zip(widths[1:], geo_widths[1:], (4, 8)))
        fused = [widths[0] + geo_widths[0] + corr[0]] + [wi + wg + extra + c for wi, wg, c in
                                                         zip(widths[1:], geo_widths[1:], corr[1:])]
        self.down = nn.ModuleList([nn.Sequential(_conv(fused[0], 32, 2), _conv(32, 32, 2)), _conv(fused[1], 32, 2)])
        self.merge = nn.Sequential(_conv(fused[2] + 64, 96), _conv(96, 96))
        self.geo_head = nn.Sequential(_conv(96, 64), nn.Conv2d(64, self.code_channels + 1 + extra, 1))
        # The heads predict a correction of the reference (G_r^pos and its mask): zero at the start, so an
        # untrained network returns the reference and the refiner stays where it is.
        nn.init.zeros_(self.geo_head[-1].weight)
        nn.init.zeros_(self.geo_head[-1].bias)
        self.mask_head = nn.Sequential(_conv(96, 96), nn.Conv2d(96, 9 * _UP * _UP, 1))

    def forward(self, query, reference, ref_geometry):
        code, mask_logit, _ = self.forward_with_flow(query, reference, ref_geometry)
        return code, mask_logit

    def forward_with_flow(self, query, reference, ref_geometry):
        """(code, mask_logit, flow or None); flow (B, 2, S, S) pixels, query to reference."""
        fq, fr, fg = self.image_enc(query), self.image_enc(reference), self.geo_enc(ref_geometry)
        # The finest level has no attention: its query features travel with the reference's geometry features.
        fused = [torch.cat([fq[0], fg[0]], 1)]
        fused += [torch.cat([q, a(q, r, g)], 1) for q, r, g, a in zip(fq[1:], fr[1:], fg[1:], self.attn)]
        if self.warp:
            fused = [torch.cat([f, local_correlation(q, r, rad)], 1)
                     for f, q, r, rad in zip(fused, fq, fr, self.corr_radius)]
        x = self.merge(torch.cat([fused[2], self.down[1](fused[1]), self.down[0](fused[0])], 1))
        coarse = self.geo_head(x)
        if self.ablation == "bilinear":
            out = F.interpolate(coarse, scale_factor=_UP, mode="bilinear", align_corners=False)
        else:
            out = convex_upsample_torch(coarse, 0.25 * self.mask_head(x), _UP)
        if not self.warp:
            ref_mask = ref_geometry[:, -1:]
            return ref_geometry[:, :-1] + out[:, :-1], 4.0 * (ref_mask - 0.5) + out[:, -1:], None
        flow = out[:, -2:]
        warped = warp_by_flow(ref_geometry, flow)
        c = self.code_channels
        return warped[:, :-1] + out[:, :c], 4.0 * (warped[:, -1:] - 0.5) + out[:, c:c + 1], flow


def geometry_loss(code, mask_logit, target_code, visible, *, mask_weight: float = 0.5) -> tuple:
    """L1 on the code inside the visible object plus ``mask_weight`` x BCE on the mask; (total, l1, bce)."""
    v = visible.unsqueeze(1).float()
    l1 = ((code - target_code).abs() * v).sum() / (v.sum() * code.shape[1]).clamp(min=1.0)
    bce = F.binary_cross_entropy_with_logits(mask_logit, v)
    return l1 + mask_weight * bce, l1, bce
