"""The sim camera's images against the pinhole model perception reads them with (sim_backend/world.py): a pixel
of the render must see what the intrinsics say it sees, or every grasp the sim plans is off by the difference."""

from __future__ import annotations

import numpy as np

from cell.config import CellConfig
from perception.cloud import depth_to_points
from sim_backend.world import SimWorld


def test_a_box_top_is_seen_where_it_is():
    cfg = CellConfig()
    world = SimWorld(cfg, np.random.default_rng(0))
    try:
        pb, c = world.pb, world.client
        K, T = world.intrinsics, world.T_base_camera
        cx, cy, cz = cfg.bin.center
        hx, hy, hz = 0.02, 0.05, 0.02
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[hx, hy, hz], physicsClientId=c)
        offsets = []
        # Boxes at sub-pixel positions all over the bin: the midpoint between the outermost pixels of its top
        # falls on the box's centre, on average, where the image is where the pinhole model puts it.
        for ox, oy in np.random.default_rng(1).uniform(-0.15, 0.15, size=(16, 2)):
            body = pb.createMultiBody(0, shape, -1, [cx + ox, cy + oy, cz + hz], physicsClientId=c)
            _, depth, seg = world.render()
            P, _ = depth_to_points(depth, K, T, mask=seg == body)   # as perception back-projects it
            top = P[np.abs(P[:, 2] - (cz + 2 * hz)) < 1e-3].astype(np.float64)
            assert len(top) > 100
            mid = (top[:, :2].min(axis=0) + top[:, :2].max(axis=0)) / 2
            offsets.append(mid - (cx + ox, cy + oy))
            pb.removeBody(body, physicsClientId=c)
    finally:
        world.close()
    offsets = np.array(offsets)
    # A pixel is 2.1 mm here: half a pixel off would be about 1 mm in x and in y.
    assert np.all(np.abs(offsets.mean(axis=0)) < 0.0004)
    assert np.all(np.abs(offsets) < 0.0025)
