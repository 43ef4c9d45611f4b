"""The relative-pose network g(G_q^pos, G_r^pos) -> delta pose and its losses (paper Sec. 3.2), in torch.

The network compares the query's estimated geometry with the reference's rendered at the current pose
and predicts the step (r6, vx, vy, vz) of :func:`refpose_cv.refine_views.apply_delta`: a rotation in the
camera frame (6D, Gram-Schmidt), a shift of the projected origin in crop sizes and a log depth ratio.
Its last layer starts at the identity step.

Loss (DProST): on a 4 x 4 x 4 grid over the object's bounding box, the **grid-matching** loss (3D
distance of the grid under the predicted and the true pose, in diameters) plus the **grid-distance**
loss (distance of their projections in the crop, in crop sizes). Over M iterations the **sequence loss**
is sum_m gamma^(M - m) L_pose^(m) (:func:`sequence_weights`).
"""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["RelPoseNet", "rotation_from_6d_torch", "apply_delta_torch", "grid_losses", "sequence_weights",
           "sequence_loss"]

_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0)


def _conv(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class RelPoseNet(nn.Module):
    """(query code + mask, reference code + mask), each (B, C + 1, S, S) -> delta (B, 9)."""

    def __init__(self, channels: int = 31, widths=(32, 48, 64, 96), size: int = 64):
        super().__init__()
        layers, c = [], 2 * channels
        for w in widths:
            layers += [_conv(c, w, 2), _conv(w, w)]
            c = w
        self.body = nn.Sequential(*layers)
        cells = (size // 2 ** len(widths)) ** 2
        # LeakyReLU in the head: with ReLU a first large step left every hidden unit dead (a constant output).
        self.fc = nn.Sequential(nn.Flatten(), nn.Linear(c * cells, 256), nn.LeakyReLU(0.1), nn.Linear(256, 9))
        nn.init.zeros_(self.fc[-1].weight)
        with torch.no_grad():
            self.fc[-1].bias.copy_(torch.tensor(_IDENTITY))

    def forward(self, query_code, ref_code):
        return self.fc(self.body(torch.cat([query_code, ref_code], 1)))


def rotation_from_6d_torch(r6: torch.Tensor) -> torch.Tensor:
    """(B, 6) -> (B, 3, 3), columns by Gram-Schmidt (as :func:`refpose_cv.refine_views.rotation_from_6d`)."""
    a, b = r6[:, :3], r6[:, 3:6]
    x = a / a.norm(dim=1, keepdim=True).clamp(min=1e-9)
    b = b - x * (x * b).sum(1, keepdim=True)
    y = b / b.norm(dim=1, keepdim=True).clamp(min=1e-9)
    return torch.stack([x, y, torch.cross(x, y, dim=1)], dim=2)


def apply_delta_torch(R, t, delta, K, size: int) -> tuple:
    """Batched :func:`refpose_cv.refine_views.apply_delta`: R (B, 3, 3), t (B, 3) mm, delta (B, 9), K (B, 3, 3)."""
    uvw = torch.einsum("bij,bj->bi", K, t)
    uv = uvw[:, :2] / uvw[:, 2:3]
    z = t[:, 2:3] * torch.exp(delta[:, 8:9].clamp(-1.0, 1.0))
    uv1 = uv + delta[:, 6:8] * size
    ones = torch.ones_like(z)
    ray = torch.linalg.solve(K, torch.cat([uv1, ones], 1).unsqueeze(2)).squeeze(2)
    return rotation_from_6d_torch(delta[:, :6]) @ R, ray * z


def _project(X, K):
    p = torch.einsum("bij,bnj->bni", K, X)
    return p[..., :2] / p[..., 2:3].clamp(min=1e-6)


def grid_losses(R, t, R_gt, t_gt, grid, diameter, K, size: int) -> tuple:
    """(grid-matching, grid-distance) losses, each (B,).

    grid : (B, n, 3) mm, points over the object's bounding box; diameter : (B,) mm.
    """
    X = torch.einsum("bij,bnj->bni", R, grid) + t[:, None]
    X_gt = torch.einsum("bij,bnj->bni", R_gt, grid) + t_gt[:, None]
    match = (X - X_gt).norm(dim=2).mean(1) / diameter
    dist = (_project(X, K) - _project(X_gt, K)).norm(dim=2).mean(1) / size
    return match, dist


def sequence_weights(M: int, gamma: float = 0.8) -> torch.Tensor:
    """(M,) weights gamma^(M - m) of iterations m = 1 .. M (the last iteration weighs 1)."""
    if M < 1:
        raise ValueError(f"M: expected >= 1, got {M}")
    return torch.tensor([gamma ** (M - m) for m in range(1, M + 1)], dtype=torch.float32)


def sequence_loss(losses, gamma: float = 0.8) -> torch.Tensor:
    """sum_m gamma^(M - m) L^(m) over a list of M scalar losses (iteration order)."""
    w = sequence_weights(len(losses), gamma)
    return sum(wi * li for wi, li in zip(w, losses))
