"""The swept-gripper check (planning/collision.py): what blocks a grasp, the box search against a brute-force
one, and the answers :func:`first_clear` keeps for one bin cloud."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cell.config import CellConfig
from cell.types import Grasp
from planning import collision
from tests.support.geometry import box_surface

CFG = CellConfig()
BIN = CFG.bin.geometry()
GRIP = CFG.gripper


def _top_down(x: float, width: float, z: float = 0.03) -> Grasp:
    """A vertical grasp closing along base x, centred at (x, 0, z)."""
    b = np.array([1.0, 0.0, 0.0])
    return Grasp(contact=np.array([x - width / 2, 0.0, z]), width=width, approach=np.array([0.0, 0.0, -1.0]),
                 baseline=b)


def test_a_lone_box_is_clear_and_a_neighbour_in_a_finger_path_blocks_it():
    box = box_surface((0.68, -0.02, 0.0), (0.72, 0.02, 0.05))   # 4 cm across x, 5 cm tall
    g = _top_down(0.70, 0.04)
    assert not collision.sweep_collisions([g], box, BIN, GRIP)[0]
    # A neighbour 3 cm away stands where the +x finger comes down (its inner face is 8 mm beyond the contact).
    neighbour = box_surface((0.73, -0.02, 0.0), (0.76, 0.02, 0.06))
    assert collision.sweep_collisions([g], np.concatenate([box, neighbour]), BIN, GRIP)[0]
    # The same box at 10 cm leaves the finger's path free.
    far = neighbour + np.array([0.07, 0.0, 0.0], dtype=np.float32)
    assert not collision.sweep_collisions([g], np.concatenate([box, far]), BIN, GRIP)[0]
    # Too narrow an opening puts a finger into the box itself.
    assert collision.sweep_collisions([_top_down(0.70, 0.02)], box, BIN, GRIP)[0]
    # Next to a wall the finger meets the wall.
    wall_x = BIN.center[0] + BIN.size_x / 2
    assert collision.sweep_collisions([_top_down(wall_x - 0.03, 0.04)], np.zeros((0, 3)), BIN, GRIP)[0]


def test_the_box_search_agrees_with_testing_every_point():
    rng = np.random.default_rng(3)
    obstacles = (rng.uniform([0.5, -0.15, 0.0], [0.9, 0.15, 0.2], size=(3000, 3))).astype(np.float32)
    K = 40
    rots = Rotation.random(K, random_state=7).as_matrix().astype(np.float32)
    centres = rng.uniform([0.55, -0.1, 0.02], [0.85, 0.1, 0.1], size=(K, 3)).astype(np.float32)
    widths = rng.uniform(0.0, GRIP.max_width, size=K)
    boxes = np.array([collision.gripper_boxes(GRIP, w) for w in widths], dtype=np.float32)
    boxes[:, :, 0, 2] = np.maximum(boxes[:, :, 0, 2], -0.08)   # shorter sweeps, so that some grasps are free
    got = collision._any_inside(obstacles, centres, rots, boxes)
    want = np.zeros(K, dtype=bool)
    for k in range(K):
        local = (obstacles - centres[k]) @ rots[k]
        in_box = [np.all((local >= boxes[k, b, 0]) & (local <= boxes[k, b, 1]), axis=1) for b in range(4)]
        in_wrist = (np.hypot(local[:, 0], local[:, 1]) <= collision.WRIST_RADIUS) & (local[:, 2] >= boxes[k, 3, 0, 2]) \
            & (local[:, 2] <= boxes[k, 3, 1, 2])
        want[k] = any(m.any() for m in in_box[:3]) or in_wrist.any()
    assert 0 < want.sum() < K   # both answers occur
    np.testing.assert_array_equal(got, want)


def test_the_wrist_behind_the_flange_meets_a_wall_that_the_slim_palm_clears():
    """A low grasp beside a wall, closing along it: the palm (25 mm to each side) and the fingers clear the wall,
    the round wrist (45 mm) behind the flange does not; a little further from the wall, or higher, it clears."""
    wall_y = BIN.center[1] + BIN.size_y / 2
    empty = np.zeros((0, 3))
    low = _top_down(0.70, 0.03, z=0.015)
    beside = Grasp(contact=low.contact + [0.0, wall_y - 0.035, 0.0], width=0.03, approach=low.approach,
                   baseline=low.baseline)
    assert collision.sweep_collisions([beside], empty, BIN, GRIP)[0]
    # Without the wrist the same grasp is clear: the palm and fingers alone do not reach the wall.
    boxes = collision.gripper_boxes(GRIP, 0.03)[:3].astype(np.float32)
    boxes[:, 0] -= collision.BIN_MARGIN
    boxes[:, 1] += collision.BIN_MARGIN
    walls = collision.bin_obstacle_points(BIN).astype(np.float32)
    assert not collision._any_inside(walls, np.array([beside.center], np.float32), beside.rotation[None].astype(np.float32),
                                     boxes[None])[0]
    # 6 cm from the wall, or with the flange above the wall's top, the wrist clears it.
    away = Grasp(contact=low.contact + [0.0, wall_y - 0.06, 0.0], width=0.03, approach=low.approach,
                 baseline=low.baseline)
    assert not collision.sweep_collisions([away], empty, BIN, GRIP)[0]
    high = Grasp(contact=beside.contact + [0.0, 0.0, BIN.wall_height - GRIP.d + 0.02 - 0.015], width=0.03,
                 approach=low.approach, baseline=low.baseline)
    assert not collision.sweep_collisions([high], empty, BIN, GRIP)[0]


def test_first_clear_keeps_the_order_and_asks_once_per_grasp_of_one_cloud(monkeypatch):
    box = box_surface((0.68, -0.02, 0.0), (0.72, 0.02, 0.05))
    scene = np.concatenate([box, box_surface((0.73, -0.02, 0.0), (0.76, 0.02, 0.06))])
    scene.setflags(write=False)
    blocked, free1, free2 = _top_down(0.70, 0.04), _top_down(0.62, 0.02, 0.01), _top_down(0.58, 0.02, 0.01)
    asked: list[int] = []
    real = collision.sweep_collisions

    def counting(grasps, *a, **kw):
        asked.append(len(grasps))
        return real(grasps, *a, **kw)

    monkeypatch.setattr(collision, "sweep_collisions", counting)
    ranked = [blocked, free1, free2]
    assert collision.first_clear(ranked, scene, BIN, GRIP, 2) == (free1, free2)
    assert collision.first_clear(ranked, scene, BIN, GRIP, 1) == (free1,)
    assert asked == [3]   # the second call reused the three answers
    # Another cloud (even with equal values) is checked afresh, and a writable one every time (it may change).
    other = scene.copy()
    other.setflags(write=False)
    assert collision.first_clear(ranked, other, BIN, GRIP, 1) == (free1,)
    assert asked == [3, 3]
    writable = scene.copy()
    assert collision.first_clear(ranked, writable, BIN, GRIP, 1) == (free1,)
    assert collision.first_clear(ranked, writable, BIN, GRIP, 1) == (free1,)
    assert asked == [3, 3, 3, 3]
    # A different gripper too.
    wide = GRIP.model_copy(update={"finger_thickness": 0.03})
    collision.first_clear(ranked, scene, BIN, wide, 1)
    assert len(asked) == 5


def test_the_opening_widens_as_far_as_the_sweep_finds_room():
    """widen_openings: the pads as far out as approach_clearance_max where nothing is in the way, halfway where
    only that fits, the default where neither does; and the sweep checks the opening a grasp carries."""
    grip = GRIP.model_copy(update={"approach_clearance_max": 0.02})
    box = box_surface((0.68, -0.02, 0.0), (0.72, 0.02, 0.05))   # 4 cm across x
    g = _top_down(0.70, 0.04)
    # Pads 8 mm outside the contacts by default; 20 mm, 14 mm (halfway) when widened. The +x finger is 12 mm
    # thick: its outer face stands at 0.740, 0.752 and 0.746; a neighbour's face beyond it leaves room.
    cases = {0.80: 0.04 + 2 * 0.02,      # neighbour far away: the widest opening
             0.749: 0.04 + 2 * 0.014,    # room for halfway only
             0.743: None}                # room for the default only: left as it was
    for near_x, opening in cases.items():
        neighbour = box_surface((near_x, -0.02, 0.0), (near_x + 0.03, 0.02, 0.06))
        scene = np.concatenate([box, neighbour])
        scene.setflags(write=False)
        assert not collision.sweep_collisions([g], scene, BIN, grip)[0]
        (w,) = collision.widen_openings([g], scene, BIN, grip)
        assert w.opening is None if opening is None else w.opening == pytest.approx(opening)
        assert not collision.sweep_collisions([w], scene, BIN, grip)[0]
        # The widest opening swept against the same scene: blocked unless it was chosen.
        wide = Grasp(contact=g.contact, width=g.width, approach=g.approach, baseline=g.baseline, opening=0.08)
        assert collision.sweep_collisions([wide], scene, BIN, grip)[0] == (opening != 0.08)
    # approach_clearance_max no wider than approach_clearance: nothing changes.
    narrow = GRIP.model_copy(update={"approach_clearance_max": GRIP.approach_clearance})
    assert collision.widen_openings([g], box, BIN, narrow)[0] is g
    assert GRIP.approach_opening(g) == GRIP.pregrasp_opening(0.04)
    assert grip.approach_opening(Grasp(contact=g.contact, width=0.04, approach=g.approach, baseline=g.baseline,
                                       opening=0.07)) == 0.07


def test_room_first_tries_the_grasps_with_room_beside_their_pads_first_in_rank_order_within_each():
    """clearance_step(room_first=True): of the clear grasps, those the sweep finds room for at
    approach_clearance_max go first, then halfway, then the rest; rank order within each. Without it the rank
    order stands."""
    from planning.selection import clearance_step

    grip = GRIP.model_copy(update={"approach_clearance_max": 0.02})
    parts, grasps = [], []
    # Five 4 cm boxes in a row along y, each with a neighbour beyond its +x finger at the gaps of the test
    # above: room for the default only, halfway, or the widest opening.
    for k, near_x in enumerate((0.743, 0.749, 0.80, 0.743, 0.80)):
        y = -0.16 + 0.08 * k
        parts += [box_surface((0.68, y - 0.02, 0.0), (0.72, y + 0.02, 0.05)),
                  box_surface((near_x, y - 0.02, 0.0), (near_x + 0.03, y + 0.02, 0.06))]
        g = _top_down(0.70, 0.04)
        grasps.append(Grasp(contact=g.contact + np.array([0.0, y, 0.0]), width=g.width, approach=g.approach,
                            baseline=g.baseline))
    scene = np.concatenate(parts)
    scene.setflags(write=False)
    plain = clearance_step(grasps, scene, BIN, grip, keep=5)
    assert [g.contact[1] for g in plain.grasps] == pytest.approx([g.contact[1] for g in grasps])
    assert all(g.opening is None for g in plain.grasps)
    roomy = clearance_step(grasps, scene, BIN, grip, keep=5, room_first=True)
    assert [g.contact[1] for g in roomy.grasps] == pytest.approx([grasps[i].contact[1] for i in (2, 4, 1, 0, 3)])
    assert [g.opening for g in roomy.grasps] == pytest.approx([0.08, 0.08, 0.068, None, None])
    # Only the kept grasps are reordered: with keep=2 the first two clear ones, the roomier first.
    two = clearance_step(grasps, scene, BIN, grip, keep=2, room_first=True)
    assert [g.contact[1] for g in two.grasps] == pytest.approx([grasps[i].contact[1] for i in (1, 0)])


def test_a_point_just_inside_a_pads_edge_blocks_unless_a_side_tolerance_is_set():
    box = box_surface((0.68, -0.02, 0.0), (0.72, 0.02, 0.05))
    g = _top_down(0.70, 0.04)
    inner = 0.02 + GRIP.approach_clearance            # the +x finger's inner face, from the grasp centre
    # A neighbour's corner 1 mm inside the +x finger's box at its edge across the closing line, at the pads'
    # height; and one 1 mm inside its inner face (the object's own side bulging out, as a rounded part does).
    edge = np.array([[0.70 + inner + GRIP.finger_thickness / 2, GRIP.finger_width / 2 - 0.001, 0.03]])
    face = np.array([[0.70 + inner + 0.001, 0.0, 0.03]])
    loose = GRIP.model_copy(update={"sweep_side_tolerance": 0.002})
    for p in (edge, face):
        cloud = np.concatenate([box, p.astype(np.float32)])
        assert collision.sweep_collisions([g], cloud, BIN, GRIP)[0]
        assert not collision.sweep_collisions([g], cloud, BIN, loose)[0]
