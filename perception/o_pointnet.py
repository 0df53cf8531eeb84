"""O-PointNet: PointNet++ per-point segmentation with two heads (paper IV-C5).

For every point of a PGA's single-view cloud it predicts a contact score ``s`` (a logit; sigmoid > 0.5 means a
first contact) and a width class ``o`` over 10 equal bins of ``[0, w_max]`` (the prediction is the centre of
the best bin).

Input ``(B, N, 3 + C)``: xyz in metres relative to the tile cloud's centroid (axes of the base frame, so "up"
means world up, which the 60-120 deg rule needs), then C features per point (by default the unit normal and
the height above the bin floor, see :func:`point_features`).

Set abstraction: farthest-point sampling (``fpsample``, on the CPU), ball grouping (k nearest inside the
radius, padded with the centre), a shared MLP and max-pooling. Feature propagation: inverse-distance
interpolation from the 3 nearest coarse points, concatenated with the skip features, shared MLP.
"""

from __future__ import annotations

import fpsample
import numpy as np
import torch
from torch import nn

from cell.errors import InputError

#: Fewest points a cloud may have (the first set abstraction samples 512).
MIN_POINTS = 64
N_WIDTH_BINS = 10


def farthest_points(xyz: torch.Tensor, n: int) -> torch.Tensor:
    """(B, n) indices of farthest-point samples of each cloud (deterministic: starts at point 0)."""
    B, N, _ = xyz.shape
    if n >= N:
        return torch.arange(N, device=xyz.device).repeat(B, 1)[:, :n]
    pts = xyz.detach().to("cpu", torch.float32).numpy()
    h = 3 if N <= 1024 else 5
    idx = np.stack([fpsample.bucket_fps_kdline_sampling(p, n, h=h, start_idx=0).astype(np.int64) for p in pts])
    return torch.from_numpy(idx).to(xyz.device)


def gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """points (B, N, C), idx (B, ...) → (B, ..., C)."""
    B = points.shape[0]
    flat = idx.reshape(B, -1)
    out = torch.gather(points, 1, flat.unsqueeze(-1).expand(-1, -1, points.shape[-1]))
    return out.reshape(*idx.shape, points.shape[-1])


def ball_group(xyz: torch.Tensor, centres: torch.Tensor, radius: float, k: int) -> torch.Tensor:
    """(B, S, k) indices of the k nearest points to each centre within ``radius``; slots beyond the radius
    repeat the nearest point (the centre itself, which is always in the cloud)."""
    d2 = torch.cdist(centres, xyz).square_()
    k = min(k, xyz.shape[1])
    dist, idx = d2.topk(k, dim=-1, largest=False)
    far = dist > radius * radius
    return torch.where(far, idx[..., :1].expand_as(idx), idx)


def _mlp(channels: list[int], dims: int) -> nn.Sequential:
    conv, norm = (nn.Conv2d, nn.BatchNorm2d) if dims == 2 else (nn.Conv1d, nn.BatchNorm1d)
    layers: list[nn.Module] = []
    for a, b in zip(channels[:-1], channels[1:]):
        layers += [conv(a, b, 1), norm(b), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    def __init__(self, npoint: int, radius: float, k: int, in_ch: int, mlp: list[int]):
        super().__init__()
        self.npoint, self.radius, self.k = npoint, radius, k
        self.mlp = _mlp([in_ch + 3, *mlp], dims=2)

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        centres = gather(xyz, farthest_points(xyz, self.npoint))  # (B, S, 3)
        idx = ball_group(xyz, centres, self.radius, self.k)  # (B, S, K)
        rel = (gather(xyz, idx) - centres.unsqueeze(2)) / self.radius  # (B, S, K, 3)
        grouped = rel if feats is None else torch.cat([rel, gather(feats, idx)], dim=-1)
        out = self.mlp(grouped.permute(0, 3, 2, 1))  # (B, C', K, S)
        return centres, out.max(dim=2).values.transpose(1, 2)  # (B, S, C')


class FeaturePropagation(nn.Module):
    def __init__(self, in_ch: int, mlp: list[int]):
        super().__init__()
        self.mlp = _mlp([in_ch, *mlp], dims=1)

    def forward(self, xyz_fine, xyz_coarse, feats_fine, feats_coarse) -> torch.Tensor:
        d = torch.cdist(xyz_fine, xyz_coarse)  # (B, N, S)
        k = min(3, xyz_coarse.shape[1])
        dist, idx = d.topk(k, dim=-1, largest=False)
        w = 1.0 / (dist + 1e-8)
        w = w / w.sum(dim=-1, keepdim=True)
        interp = (gather(feats_coarse, idx) * w.unsqueeze(-1)).sum(dim=2)  # (B, N, C)
        x = interp if feats_fine is None else torch.cat([interp, feats_fine], dim=-1)
        return self.mlp(x.transpose(1, 2)).transpose(1, 2)


class OPointNet(nn.Module):
    """PointNet++ (single-scale grouping) segmentation net with a score head and a width-class head."""

    def __init__(self, in_features: int = 4, n_width_bins: int = N_WIDTH_BINS,
                 radii: tuple[float, float, float] = (0.01, 0.025, 0.05),
                 npoints: tuple[int, int, int] = (512, 128, 32), k: int = 32, dropout: float = 0.3):
        super().__init__()
        self.in_features, self.n_width_bins = in_features, n_width_bins
        self.sa1 = SetAbstraction(npoints[0], radii[0], k, in_features, [32, 32, 64])
        self.sa2 = SetAbstraction(npoints[1], radii[1], k, 64, [64, 64, 128])
        self.sa3 = SetAbstraction(npoints[2], radii[2], k, 128, [128, 128, 256])
        self.fp3 = FeaturePropagation(256 + 128, [256, 256])
        self.fp2 = FeaturePropagation(256 + 64, [256, 128])
        self.fp1 = FeaturePropagation(128 + in_features, [128, 128, 128])
        self.score_head = nn.Sequential(nn.Conv1d(128, 64, 1), nn.BatchNorm1d(64), nn.ReLU(inplace=True),
                                        nn.Dropout(dropout), nn.Conv1d(64, 1, 1))
        self.width_head = nn.Sequential(nn.Conv1d(128, 64, 1), nn.BatchNorm1d(64), nn.ReLU(inplace=True),
                                        nn.Dropout(dropout), nn.Conv1d(64, n_width_bins, 1))

    def forward(self, cloud: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """cloud (B, N, 3 + C) → score logits (B, N), width logits (B, N, n_width_bins)."""
        xyz, feats = cloud[..., :3].contiguous(), cloud[..., 3:].contiguous()
        feats0 = feats if feats.shape[-1] else None
        x1, f1 = self.sa1(xyz, feats0)
        x2, f2 = self.sa2(x1, f1)
        x3, f3 = self.sa3(x2, f2)
        f2 = self.fp3(x2, x3, f2, f3)
        f1 = self.fp2(x1, x2, f1, f2)
        f0 = self.fp1(xyz, x1, feats0, f1).transpose(1, 2)  # (B, 128, N)
        return self.score_head(f0).squeeze(1), self.width_head(f0).transpose(1, 2)


def point_features(points: np.ndarray, normals: np.ndarray, floor_z: float) -> np.ndarray:
    """The network input of one tile cloud: (N, 7) float32 = xyz minus the centroid, the unit normal, and
    the height above the bin floor. The same function makes training and run-time inputs."""
    P = np.asarray(points, dtype=np.float64)
    centroid = P.mean(axis=0)
    return np.concatenate([P - centroid, np.asarray(normals, dtype=np.float64),
                           (P[:, 2:3] - floor_z)], axis=1).astype(np.float32)


def check_cloud(cloud: np.ndarray | torch.Tensor, in_features: int) -> torch.Tensor:
    """Validate a batch of clouds ``(B, N, 3 + in_features)`` (or one ``(N, ...)``) and return a float32 tensor."""
    t = torch.as_tensor(cloud if isinstance(cloud, torch.Tensor) else np.asarray(cloud), dtype=torch.float32)
    if t.ndim == 2:
        t = t.unsqueeze(0)
    want = 3 + in_features
    if t.ndim != 3 or t.shape[-1] != want:
        raise InputError(f"O-PointNet takes clouds of shape (B, N, {want}) (xyz + {in_features} features), "
                         f"got {tuple(t.shape)}")
    if t.shape[1] < MIN_POINTS:
        raise InputError(f"O-PointNet needs at least {MIN_POINTS} points per cloud, got {t.shape[1]}: the tile is "
                         "too sparse to plan on")
    if not torch.isfinite(t).all():
        raise InputError("O-PointNet input contains NaN or inf: drop invalid depth pixels before building the cloud")
    return t


def width_centres(w_max: float, n_bins: int = N_WIDTH_BINS) -> np.ndarray:
    """Centres of the width classes: bin i covers [i, i+1) * w_max / n_bins."""
    return (np.arange(n_bins) + 0.5) * (w_max / n_bins)
