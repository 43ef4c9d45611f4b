"""The template classifier network (torch; exported to ONNX for the runtime).

Paper Sec. 3 (selection): a classifier on a correlation volume between query and template features
plus context, a small CNN head, one logit, BCE. Here, from scratch (no pretrained flow network on the
CPU budget):

- encoder E, shared by query and template: 4 x s x s (locally normalised gray + BGR, s = 64) ->
  C x s/4 x s/4 (C = 32), five 3x3 conv + BN + ReLU layers, two of stride 2, then a 1x1 projection;
- local correlation volume: for each query feature cell, the cosine similarity with the template's
  cells within radius r = 3 ((2r + 1)^2 = 49 channels, 12 input pixels = 48 crop pixels at 256);
- head: [correlation (49), reduced query and template features (2 x 16)] -> three 3x3 convs (two of
  stride 2) -> global average and max pooling -> linear -> logit.

The exported graph (:class:`PairScorer`) takes the query images and the cached template features plus
index vectors that say which (query image, template) each pair uses, so one call encodes only the
A' distinct rotated queries and scores all P pairs.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

__all__ = ["Encoder", "CorrelationHead", "TemplateClassifier", "PairScorer", "local_correlation"]


def _conv(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class Encoder(nn.Module):
    """E: (B, 4, s, s) float in [0, 255] -> (B, C, s/4, s/4), unit-norm along C."""

    def __init__(self, channels: int = 32):
        super().__init__()
        self.body = nn.Sequential(_conv(4, 24, 2), _conv(24, 32), _conv(32, 48, 2), _conv(48, 48), _conv(48, 48))
        self.proj = nn.Conv2d(48, channels, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x * (1.0 / 127.5) - 1.0  # uint8 range -> [-1, 1], inside the graph
        return F.normalize(self.proj(self.body(x)), dim=1)


def local_correlation(fq: torch.Tensor, ft: torch.Tensor, radius: int) -> torch.Tensor:
    """Cosine correlation (B, (2r+1)^2, h, w) of each query cell with template cells within ``radius``.

    Written with pad + slices (no custom op) so that it exports to plain ONNX.
    """
    h, w = fq.shape[-2:]
    ftp = F.pad(ft, (radius, radius, radius, radius))
    out = [(fq * ftp[:, :, dy:dy + h, dx:dx + w]).sum(1, keepdim=True)
           for dy in range(2 * radius + 1) for dx in range(2 * radius + 1)]
    return torch.cat(out, dim=1)


class CorrelationHead(nn.Module):
    """Head: query and template features (P, C, h, w) each -> logit (P,)."""

    def __init__(self, channels: int = 32, radius: int = 3, context: int = 16, width: int = 64):
        super().__init__()
        self.radius = radius
        self.reduce_q = nn.Conv2d(channels, context, 1)
        self.reduce_t = nn.Conv2d(channels, context, 1)
        n_corr = (2 * radius + 1) ** 2
        self.body = nn.Sequential(_conv(n_corr + 2 * context, width), _conv(width, width, 2),
                                  _conv(width, width + 32, 2))
        self.fc = nn.Linear(2 * (width + 32), 1)

    def forward(self, fq: torch.Tensor, ft: torch.Tensor) -> torch.Tensor:
        corr = local_correlation(fq, ft, self.radius)
        x = self.body(torch.cat([corr, self.reduce_q(fq), self.reduce_t(ft)], dim=1))
        x = torch.cat([x.mean(dim=(2, 3)), x.amax(dim=(2, 3))], dim=1)
        return self.fc(x).squeeze(1)


class TemplateClassifier(nn.Module):
    """Encoder + head, for training: (query images (P, 4, s, s), template images (P, 4, s, s)) -> logits (P,)."""

    def __init__(self, channels: int = 32, radius: int = 3):
        super().__init__()
        self.encoder = Encoder(channels)
        self.head = CorrelationHead(channels, radius)

    def forward(self, q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        f = self.encoder(torch.cat([q, t], dim=0))
        return self.head(f[: len(q)], f[len(q):])


class PairScorer(nn.Module):
    """The exported graph: (query_images, template_features, pair_query, pair_template) -> (logits, query_features)."""

    def __init__(self, model: TemplateClassifier):
        super().__init__()
        self.model = model

    def forward(self, query_images, template_features, pair_query, pair_template):
        fq = self.model.encoder(query_images)
        logits = self.model.head(fq.index_select(0, pair_query), template_features.index_select(0, pair_template))
        return logits, fq
