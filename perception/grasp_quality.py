"""A grasp-quality model trained on executed grasps: the probability that a grasp holds through the lift and the
transport, from the bin cloud around it.

The paper ranks grasps by an analytic rule (the highest first); what decides a pick is whether it held. The
outcomes data set (``python -m sim_backend.datagen outcomes``) executes the shipped planner's grasps and
perturbations of them in the sim cell and records whether each held; this network learns that label
(``python -m perception.train quality``), and the learned planner can rank its candidates by it
(``perception.ranking = "outcome"``, the highest grasp first among equal predictions).

Input per grasp: the bin cloud's points within :data:`LOCAL_RADIUS` of the grasp centre, in the grasp frame
(x along the baseline b, y = a x b, z along the approach a), :data:`QUALITY_POINTS` of them (farthest-point
sampling, repeats when fewer), divided by the radius; and three numbers: the width over the gripper's stroke,
``-a_z`` (1 for a vertical approach) and the centre's height above the bin floor over 0.1 m. The network is a
small PointNet: a shared MLP on the points, max-pooling, and an MLP on the pooled features with the numbers.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from cell.types import Grasp

__all__ = ["LOCAL_RADIUS", "QUALITY_POINTS", "GraspQualityNet", "local_cloud", "grasp_inputs", "inputs_from_local",
           "rank_by_quality", "roc_auc"]

#: Radius of the local cloud around the grasp centre (m), as the outcomes data set stores it.
LOCAL_RADIUS = 0.05
#: Points per grasp the network sees.
QUALITY_POINTS = 128
#: Numbers per grasp besides the points.
N_SCALARS = 3
#: Height scale of the centre above the floor (m).
HEIGHT_SCALE = 0.1


class GraspQualityNet(nn.Module):
    """Points ``(B, N, 3)`` and scalars ``(B, N_SCALARS)`` -> a logit per grasp ``(B,)``."""

    def __init__(self, widths: Sequence[int] = (32, 64, 128), head: int = 64, dropout: float = 0.2):
        super().__init__()
        layers, c = [], 3
        for w in widths:
            layers += [nn.Conv1d(c, w, 1), nn.BatchNorm1d(w), nn.ReLU()]
            c = w
        self.points = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(c + N_SCALARS, head), nn.ReLU(), nn.Dropout(dropout), nn.Linear(head, 1))

    def forward(self, points: torch.Tensor, scalars: torch.Tensor) -> torch.Tensor:
        f = self.points(points.transpose(1, 2)).amax(dim=2)
        return self.head(torch.cat([f, scalars], dim=1)).squeeze(1)


def local_cloud(points: np.ndarray, g: Grasp, radius: float, n: int) -> tuple[np.ndarray, np.ndarray, int]:
    """The points within ``radius`` of the grasp centre in the grasp frame, a fixed count ``n`` (farthest-point
    sampling when more, repeats when fewer: :func:`perception.dataset.fixed_count`), the mask of their first uses
    and how many there were; no point: zeros and an all-False mask."""
    from perception.dataset import fixed_count

    c = np.asarray(g.center, dtype=float)
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    near = pts[np.linalg.norm(pts - c, axis=1) <= radius] if len(pts) else np.zeros((0, 3))
    if not len(near):
        return np.zeros((n, 3), np.float32), np.zeros(n, bool), 0
    local = ((near - c) @ np.asarray(g.rotation, dtype=float)).astype(np.float32)
    idx, mask = fixed_count(local, n)
    return local[idx], mask, int(len(near))


def _scalars(width: np.ndarray, approach_z: np.ndarray, centre_z: np.ndarray, floor_z: float,
             w_max: float) -> np.ndarray:
    return np.stack([np.asarray(width, float) / w_max, -np.asarray(approach_z, float),
                     (np.asarray(centre_z, float) - floor_z) / HEIGHT_SCALE], axis=1).astype(np.float32)


def grasp_inputs(bin_points: np.ndarray, grasps: Sequence[Grasp], floor_z: float, w_max: float,
                 n_points: int = QUALITY_POINTS, radius: float = LOCAL_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """The network's inputs for ``grasps`` planned on ``bin_points``: ``(G, n_points, 3)`` and ``(G, 3)``."""
    pts = np.asarray(bin_points, dtype=float).reshape(-1, 3)
    out = np.zeros((len(grasps), n_points, 3), np.float32)
    if len(pts) and len(grasps):
        from scipy.spatial import cKDTree

        tree = cKDTree(pts)
        for i, g in enumerate(grasps):
            near = sorted(tree.query_ball_point(np.asarray(g.center, float), radius))  # the cloud's order
            if near:
                out[i] = local_cloud(pts[near], g, radius, n_points)[0]
    scalars = _scalars(np.array([g.width for g in grasps]), np.array([g.approach[2] for g in grasps]),
                       np.array([g.center[2] for g in grasps]), floor_z, w_max) if len(grasps) else \
        np.zeros((0, N_SCALARS), np.float32)
    return out / radius, scalars


def inputs_from_local(local_points: np.ndarray, local_mask: np.ndarray, width: np.ndarray, approach: np.ndarray,
                      center: np.ndarray, floor_z: float, w_max: float, n_points: int = QUALITY_POINTS,
                      radius: float = LOCAL_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """The same inputs from an outcomes data set's arrays (its ``local_points`` already in the grasp frame):
    each grasp's real points sampled down to ``n_points`` as at run time."""
    from perception.dataset import fixed_count

    out = np.zeros((len(local_points), n_points, 3), np.float32)
    for i, (p, m) in enumerate(zip(local_points, local_mask)):
        real = np.asarray(p, np.float32)[np.asarray(m, bool)]
        if len(real):
            out[i] = real[fixed_count(real, n_points)[0]]
    return out / radius, _scalars(width, np.asarray(approach)[:, 2], np.asarray(center)[:, 2], floor_z, w_max)


def rank_by_quality(grasps: Sequence[Grasp], p_held: np.ndarray, resolution: float = 0.01) -> tuple[Grasp, ...]:
    """Best first: the higher predicted probability of holding (rounded to ``resolution``), then the paper's rule
    (the higher centre), then the higher score, then input order."""
    p = np.asarray(p_held, dtype=float)
    keys = [(-round(float(p[i]) / resolution), -float(g.center[2]), -float(g.score), i) for i, g in enumerate(grasps)]
    return tuple(grasps[k[-1]] for k in sorted(keys))


def roc_auc(y_true: np.ndarray, scores: np.ndarray) -> float | None:
    """The area under the ROC curve (ties count half); None without both classes."""
    from scipy.stats import rankdata

    t = np.asarray(y_true).astype(bool).ravel()
    s = np.asarray(scores, dtype=float).ravel()
    n_pos, n_neg = int(t.sum()), int((~t).sum())
    if not n_pos or not n_neg:
        return None
    r = rankdata(s)
    return float((r[t].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))
