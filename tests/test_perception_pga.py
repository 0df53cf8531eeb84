"""perception.pga_rule: tiles, the antipodal-couple rule on synthetic depth images, scores, network input."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import BinConfig, CameraConfig, GripperConfig, PerceptionConfig, default_intrinsics
from cell.types import PGATile
from perception.pga_rule import Couples, find_couples, make_tiles, score_tiles, tile_input, top_tiles
from perception.synthetic import Box, render_depth, top_down_pose

K = default_intrinsics(CameraConfig())  # 640x480, 70 deg HFOV: fx ~ 457 px, ~2.1 mm per pixel at 0.96 m
T = top_down_pose(0.7, 0.0, 1.0)        # 1 m above the bin floor's centre
BIN = BinConfig().geometry()            # 0.6 x 0.4 m, centred at (0.7, 0, 0)
CFG = PerceptionConfig()
MAX_W = GripperConfig().max_width       # 0.11 m
BOX_A = Box((0.67, -0.03, 0.0), (0.73, 0.03, 0.04))  # 60 x 60 x 40 mm at the bin centre


def _render(*boxes, noise=0.0, seed=0):
    return render_depth(K, T, 0.0, boxes=boxes, noise_std=noise, rng=np.random.default_rng(seed))


def _pixels_of(box):
    """Rows and columns the box's top covers (noise-free render of the box alone)."""
    d = _render(box)
    rows, cols = np.nonzero(d < 0.995)
    return rows.min(), rows.max(), cols.min(), cols.max()


def _points(c: Couples) -> np.ndarray:
    return np.vstack([c.p1, c.p2])


def _dist_to_rect_border(p, rect):
    r0, r1, c0, c1 = rect
    return np.minimum.reduce([np.abs(p[:, 0] - r0), np.abs(p[:, 0] - r1), np.abs(p[:, 1] - c0),
                              np.abs(p[:, 1] - c1)])


def _covering_tiles(tiles, rect):
    r0, r1, c0, c1 = rect
    return [t for t in tiles if t.row0 <= r0 and r1 < t.row1 and t.col0 <= c0 and c1 < t.col1]


# --------------------------------------------------------------------------------------------------------------
# tiles


def test_make_tiles_spans_the_bin_in_row_major_order():
    tiles = make_tiles(K, T, BIN, CFG)
    assert len(tiles) == 60 and [t.index for t in tiles] == list(range(60))
    assert all(t.score == 0.0 and t.n_couples == 0 for t in tiles)
    side = 0.14 * K.fx / 1.0  # 64 px at floor depth
    for t in tiles:
        assert abs((t.col1 - t.col0) - side) <= 1.0 and abs((t.row1 - t.row0) - side) <= 1.0
    u = lambda x: K.cx + K.fx * (x - 0.7)          # noqa: E731  column of base x on the floor
    v = lambda y: K.cy - K.fy * y                  # noqa: E731  row of base y (camera y = base -y)
    # first and last tiles touch the inner walls
    assert abs(tiles[0].col0 - u(0.4)) <= 1 and abs(tiles[9].col1 - u(1.0)) <= 1
    assert abs(tiles[0].row1 - v(-0.2)) <= 1 and abs(tiles[50].row0 - v(0.2)) <= 1
    # index = iy * tiles_x + ix: +1 steps along base +x (right), +10 along base +y (up in the image)
    assert tiles[1].col0 > tiles[0].col0 and tiles[1].row0 == tiles[0].row0
    assert tiles[10].row0 < tiles[0].row0 and tiles[10].col0 == tiles[0].col0
    # even spread: constant steps
    steps = np.diff([t.col0 for t in tiles[:10]])
    assert steps.max() - steps.min() <= 1
    small = make_tiles(K, T, BIN, CFG.model_copy(update={"tiles_x": 3, "tiles_y": 2}))
    assert len(small) == 6


# --------------------------------------------------------------------------------------------------------------
# the couple rule


@pytest.mark.parametrize("noise", [0.0, 0.001])
def test_box_60mm_gives_couples_and_a_pga(noise):
    rect = _pixels_of(BOX_A)
    depth = _render(BOX_A, noise=noise)
    c = find_couples(depth, K, CFG, MAX_W)
    assert len(c) >= 50
    pts = _points(c)
    # every couple point is on the box's contour, on the object (near) side
    assert _dist_to_rect_border(pts, rect).max() <= 1
    assert np.all(depth[pts[:, 0], pts[:, 1]] < 0.97)
    assert np.all((c.width_m > 0.05) & (c.width_m < 0.09))  # 60 mm across, up to the 85 mm diagonal
    # straight across: same row, opposite edges, ~ 27 px * 2.1 mm
    across = (c.p1[:, 0] == c.p2[:, 0]) & (np.abs(c.p1[:, 1] - c.p2[:, 1]) == rect[3] - rect[2])
    assert across.any()
    assert np.all((c.width_m[across] > 0.055) & (c.width_m[across] < 0.060))

    tiles = score_tiles(depth, K, make_tiles(K, T, BIN, CFG), CFG, MAX_W)
    covering = _covering_tiles(tiles, rect)
    assert covering and all(t.is_pga and t.n_couples >= CFG.min_couples for t in covering)
    empty = tiles[0]  # bin corner, far from the box
    assert empty.n_couples == 0 and empty.score == 0.0 and not empty.is_pga


@pytest.mark.parametrize("noise", [0.0, 0.001])
def test_box_wider_than_the_gripper_gives_no_couples(noise):
    wide = Box((0.625, -0.075, 0.0), (0.775, 0.075, 0.04))  # 150 x 150 mm
    depth = _render(wide, noise=noise)
    assert len(find_couples(depth, K, CFG, MAX_W)) == 0
    tiles = score_tiles(depth, K, make_tiles(K, T, BIN, CFG), CFG, MAX_W)
    assert not any(t.is_pga for t in tiles) and top_tiles(tiles, 2) == ()
    # the same box is graspable by a wide enough gripper: the width test is what rejects it
    assert len(find_couples(depth, K, CFG, 0.2)) > 0


def test_width_is_the_3d_distance():
    # A 100 mm tall box against a 20 mm one: their outer edges are 100 mm apart across the image but 128 mm
    # apart in 3-D (80 mm of height between them), more than the gripper opens.
    tall, low = Box((0.62, -0.03, 0.0), (0.67, 0.03, 0.10)), Box((0.67, -0.03, 0.0), (0.72, 0.03, 0.02))
    c = find_couples(_render(tall, low), K, CFG, MAX_W)
    assert len(c) > 0 and np.all(c.width_m < MAX_W)
    wide = find_couples(_render(tall, low), K, CFG, 0.2)
    assert np.any((wide.width_m > 0.12) & (wide.width_m < 0.135))  # that couple exists for a wider gripper


def _on_right_edge(c, rect):
    pts = _points(c)
    r0, r1, _, c1 = rect
    return np.count_nonzero((pts[:, 1] == c1) & (pts[:, 0] > r0 + 3) & (pts[:, 0] < r1 - 3))


@pytest.mark.parametrize("neighbour_top", [0.035, 0.05])
def test_box_touched_by_another_box_has_no_couples_on_that_side(neighbour_top):
    rect = _pixels_of(BOX_A)
    alone = find_couples(_render(BOX_A), K, CFG, MAX_W)
    assert _on_right_edge(alone, rect) >= 5  # control: the free right edge makes couples
    touching = Box((0.73, -0.03, 0.0), (0.79, 0.03, neighbour_top))  # against A's +x face
    c = find_couples(_render(BOX_A, touching, noise=0.0005), K, CFG, MAX_W)
    assert _on_right_edge(c, rect) == 0
    assert len(c) >= 5  # A is still graspable across y
    # a gap wider than a finger (30 mm > 15 mm) frees that side again
    apart = Box((0.76, -0.03, 0.0), (0.82, 0.03, neighbour_top))
    assert _on_right_edge(find_couples(_render(BOX_A, apart), K, CFG, MAX_W), rect) >= 5


def test_a_gap_between_two_boxes_is_not_a_couple():
    # Across the 40 mm gap the two inner faces' gradients are opposite but point *toward* each other (a
    # valley): the segment runs along the first gradient, not against it.
    left, right = Box((0.60, -0.03, 0.0), (0.66, 0.03, 0.04)), Box((0.70, -0.03, 0.0), (0.76, 0.03, 0.04))
    rl, rr = _pixels_of(left), _pixels_of(right)
    c = find_couples(_render(left, right), K, CFG, MAX_W)
    assert len(c) > 0
    # near a box's -x or +x edge (within 2 px: off-centre boxes show a sliver of their inner side face)
    near = lambda p, col: np.abs(p[:, 1] - col) <= 2  # noqa: E731
    bridges = (near(c.p1, rl[3]) & near(c.p2, rr[2])) | (near(c.p1, rr[2]) & near(c.p2, rl[3]))
    assert not bridges.any()
    left_across = (near(c.p1, rl[2]) & near(c.p2, rl[3])) | (near(c.p1, rl[3]) & near(c.p2, rl[2]))
    assert left_across.any()  # each box alone is still gripped across its 60 mm


def _trapezoid_depth(slant_deg):
    """Floor at 1 m and a 40 mm high trapezoid: 130 mm tall in the image (top/bottom too far apart to pair),
    its left and right sides leaning outward by +-slant_deg from vertical."""
    import cv2

    depth = np.full((480, 640), 1.0, np.float32)
    h = 62                                     # ~130 mm at 0.96 m
    half_mid = 17                              # ~72 mm across at mid height
    lean = h / 2 * np.tan(np.radians(slant_deg))
    top, bot = 240 - h / 2, 240 + h / 2
    poly = np.array([[320 - half_mid + lean, top], [320 + half_mid - lean, top],
                     [320 + half_mid + lean, bot], [320 - half_mid - lean, bot]])
    cv2.fillPoly(depth, [np.round(poly).astype(np.int32)], 0.96)
    return depth


def _side_to_side(depth, c: Couples) -> int:
    """Couples joining the left side to the right side of the shape, away from its corners."""
    rows = np.nonzero((depth < 0.99).any(axis=1))[0]
    left = np.array([np.nonzero(r < 0.99)[0].min() if (r < 0.99).any() else -99 for r in depth])
    right = np.array([np.nonzero(r < 0.99)[0].max() if (r < 0.99).any() else -99 for r in depth])

    def on(p, edge):
        return (np.abs(p[:, 1] - edge[p[:, 0]]) <= 1) & (p[:, 0] > rows.min() + 6) & (p[:, 0] < rows.max() - 6)

    return int(np.count_nonzero((on(c.p1, left) & on(c.p2, right)) | (on(c.p1, right) & on(c.p2, left))))


def test_couples_need_opposite_gradients():
    # Sides leaning 15 deg each way: each side's normal is within 15 deg of the horizontal segment joining
    # them (so they "face" each other) but the two normals are 30 deg from opposite: no couple across.
    leaning = _trapezoid_depth(15.0)
    assert _side_to_side(leaning, find_couples(leaning, K, CFG, MAX_W)) == 0
    steep = _trapezoid_depth(5.0)  # 10 deg from opposite: couples across
    assert _side_to_side(steep, find_couples(steep, K, CFG, MAX_W)) >= 5


def test_invalid_pixels_make_no_couples():
    floor = _render()
    holes = floor.copy()
    holes[200:230, 300:330] = 0.0        # a 30 px (~63 mm) square of no return
    holes[100:104, :] = np.nan           # a NaN stripe across the image
    holes[300:330, 100:106] = 0.0
    assert len(find_couples(holes, K, CFG, MAX_W)) == 0

    rect = _pixels_of(BOX_A)
    striped = _render(BOX_A)
    striped[236:243, 250:400] = np.nan   # across the box top and onto the floor either side
    c = find_couples(striped, K, CFG, MAX_W)
    pts = _points(c)
    assert len(c) > 0 and _dist_to_rect_border(pts, rect).max() <= 3  # real edges only
    assert np.all(np.isfinite(striped[pts[:, 0], pts[:, 1]]))


def test_an_edge_seen_across_a_shadow_band_still_counts():
    rect = _pixels_of(BOX_A)
    shadowed = _render(BOX_A)
    shadowed[rect[0]:rect[1] + 1, rect[3] + 1:rect[3] + 5] = 0.0  # 4 px of no return beside the +x face
    assert _on_right_edge(find_couples(shadowed, K, CFG, MAX_W), rect) >= 5


def test_box_argument_limits_the_search():
    depth = _render(BOX_A)
    rect = _pixels_of(BOX_A)
    box = (rect[0] - 5, rect[1] + 6, rect[2] - 5, rect[3] - 10)  # cuts off the +x edge
    c = find_couples(depth, K, CFG, MAX_W, box=box)
    pts = _points(c)
    assert len(c) > 0
    assert np.all((pts[:, 0] >= box[0]) & (pts[:, 0] < box[1]) & (pts[:, 1] >= box[2]) & (pts[:, 1] < box[3]))
    assert len(find_couples(depth, K, CFG, MAX_W, box=(0, 100, 0, 100))) == 0


# --------------------------------------------------------------------------------------------------------------
# scores and selection


def test_score_tiles_counts_couples_inside_each_tile():
    depth = _render(BOX_A, Box((0.50, 0.08, 0.0), (0.54, 0.12, 0.05)))
    tiles = make_tiles(K, T, BIN, CFG)
    scored = score_tiles(depth, K, tiles, CFG, MAX_W)
    r0 = min(t.row0 for t in tiles)
    r1 = max(t.row1 for t in tiles)
    c0 = min(t.col0 for t in tiles)
    c1 = max(t.col1 for t in tiles)
    c = find_couples(depth, K, CFG, MAX_W, box=(r0, r1, c0, c1))
    for t, s in zip(tiles, scored):
        assert (s.index, s.row0, s.row1, s.col0, s.col1) == (t.index, t.row0, t.row1, t.col0, t.col1)
        inside = lambda p: (p[:, 0] >= t.row0) & (p[:, 0] < t.row1) & (p[:, 1] >= t.col0) & (p[:, 1] < t.col1)  # noqa
        n = int(np.count_nonzero(inside(c.p1) & inside(c.p2)))
        assert s.n_couples == n
        assert s.score == pytest.approx(n / (n + CFG.min_couples))
        assert s.is_pga == (n >= CFG.min_couples)
    assert sum(s.is_pga for s in scored) >= 2 and sum(not s.is_pga for s in scored) >= 10


def test_top_tiles_orders_by_score_then_index_and_skips_empty_tiles():
    mk = lambda i, s, n: PGATile(index=i, row0=0, col0=0, row1=1, col1=1, score=s, n_couples=n)  # noqa: E731
    tiles = (mk(0, 0.9, 9), mk(1, 0.95, 19), mk(2, 0.9, 9), mk(3, 0.0, 0), mk(4, 0.5, 5), mk(5, 0.0, 0))
    assert [t.index for t in top_tiles(tiles, 2)] == [1, 0]
    assert [t.index for t in top_tiles(tiles, 3)] == [1, 0, 2]
    assert [t.index for t in top_tiles(tiles, 10)] == [1, 0, 2, 4]
    assert top_tiles(tiles[3:4], 2) == ()


def test_tile_input_fills_resizes_and_normalises():
    depth = np.full((480, 640), 1.0, np.float32)
    depth[100:120, 100:120] = 0.96   # object 40 mm up in the tile's corner quarter
    depth[140:160, 140:160] = 0.0    # hole: becomes the tile's farthest depth (background)
    depth[100:110, 150:160] = 0.8    # tall object: clipped
    tile = PGATile(index=0, row0=100, col0=100, row1=164, col1=164, score=0.0)
    x = tile_input(depth, tile, 32)
    assert x.shape == (32, 32) and x.dtype == np.float32
    np.testing.assert_allclose(x[0:10, 0:10], (0.96 - 1.0) / 0.05, atol=1e-5)
    np.testing.assert_allclose(x[20:30, 20:30], 0.0, atol=1e-6)   # the hole reads as the floor
    np.testing.assert_allclose(x[0:5, 25:30], -3.0)               # (0.8 - 1) / 0.05 = -4 -> -3
    assert np.abs(x).max() <= 3.0
    nothing = np.zeros((480, 640), np.float32)
    assert np.all(tile_input(nothing, tile, 16) == 0.0)
