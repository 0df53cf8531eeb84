"""The trivial baseline planner of the benchmark: straight down at the highest point of the bin cloud, closing
across the local minor axis. It shows how hard (or easy) the sim is: if it scores close to the two-step
planners, the sim is too lenient.

For the ``CANDIDATES`` highest, mutually distant points of the bin cloud: the points within ``RADIUS`` (xy)
and less than ``DEPTH`` below it are its local top; their principal axes in xy give the minor axis ``b`` and
the width ``w`` (extent along ``b`` plus a margin). The grasp: approach ``a = -z``, baseline ``b`` horizontal,
centre ``DEPTH / 2`` below the top point, first contact at ``centre - (w/2) b``.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from cell.config import CellConfig
from cell.types import BinGeometry, Grasp, PlanResult, PlanTimings, RGBDFrame
from planning.selection import select_grasps

RADIUS = 0.04
DEPTH = 0.03
CANDIDATES = 8
SEPARATION = 0.03
WIDTH_MARGIN = 0.004


class TopDownPlanner:
    name = "topdown"

    def __init__(self, cfg: CellConfig):
        self.cfg = cfg

    def plan(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
        from perception.cloud import crop_to_bin, depth_to_points

        t0 = time.perf_counter()
        pts, _ = depth_to_points(frame.depth, frame.intrinsics, frame.T_base_camera)
        pts = np.asarray(pts, dtype=np.float64)
        pts = pts[np.asarray(crop_to_bin(pts, bin, margin=0.01), dtype=bool)]
        cloud_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        above = pts[pts[:, 2] > bin.floor_z + 0.01]
        if len(above) < 50:
            return PlanResult((), timings=PlanTimings(cloud_s=cloud_s), reason="bin empty", bin_empty=True)
        tree = cKDTree(above[:, :2])
        order = np.argsort(-above[:, 2])
        chosen: list[int] = []
        for i in order:
            if len(chosen) >= CANDIDATES:
                break
            if all(np.linalg.norm(above[i, :2] - above[j, :2]) >= SEPARATION for j in chosen):
                chosen.append(int(i))
        wmax = self.cfg.gripper.max_width
        grasps = []
        for i in chosen:
            top = above[i]
            local = above[tree.query_ball_point(top[:2], RADIUS)]
            local = local[local[:, 2] > top[2] - DEPTH]
            if len(local) < 10:
                continue
            xy = local[:, :2] - local[:, :2].mean(axis=0)
            evals, evecs = np.linalg.eigh(xy.T @ xy)
            minor = evecs[:, 0]
            extent = float(np.ptp(xy @ minor)) + 2 * WIDTH_MARGIN
            if extent > wmax - 0.005:
                continue
            b = np.array([minor[0], minor[1], 0.0])
            b /= np.linalg.norm(b)
            centre = np.array([*local[:, :2].mean(axis=0), top[2] - DEPTH / 2])
            grasps.append(Grasp(contact=centre - 0.5 * extent * b, width=extent, approach=np.array([0, 0, -1.0]),
                                baseline=b, score=1.0))
        ranked = select_grasps(grasps, bin)
        grasps_s = time.perf_counter() - t1
        return PlanResult(ranked, candidates=tuple(grasps), timings=PlanTimings(cloud_s=cloud_s, grasps_s=grasps_s),
                          reason="" if ranked else "no top point narrow enough for the gripper")
