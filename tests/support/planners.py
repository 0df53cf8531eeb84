"""Tiny external planners for the benchmark's `module:callable` path (used by tests)."""

from __future__ import annotations

import time

import numpy as np

from cell.types import Grasp, PlanResult


class Raises:
    name = "raises"

    def __init__(self, cfg):
        pass

    def plan(self, frame, bin):
        raise RuntimeError("deliberate failure")


class Hangs:
    name = "hangs"

    def __init__(self, cfg):
        pass

    def plan(self, frame, bin):
        time.sleep(5)
        return PlanResult(())


class Garbage:
    name = "garbage"

    def __init__(self, cfg):
        pass

    def plan(self, frame, bin):
        return {"grasp": "somewhere"}


class CentreDown:
    """The documented interface at its smallest: one top-down grasp across x at the highest point."""

    name = "centre-down"

    def __init__(self, cfg):
        self.cfg = cfg

    def plan(self, frame, bin):
        from perception.cloud import crop_to_bin, depth_to_points

        pts, _ = depth_to_points(frame.depth, frame.intrinsics, frame.T_base_camera)
        pts = pts[crop_to_bin(pts, bin, margin=0.02)]
        if len(pts) == 0:
            return PlanResult((), reason="nothing seen", bin_empty=True)
        top = pts[np.argmax(pts[:, 2])].astype(float)
        b = np.array([1.0, 0.0, 0.0])
        return [Grasp(contact=top - np.array([0.03, 0, 0.015]), width=0.06, approach=np.array([0, 0, -1.0]),
                      baseline=b)]
