"""Pictures of a few samples of a data set, drawn as the paper's Fig. 5 and Fig. 6, for a person to check labels.

    python -m sim_backend.datagen_pictures DIR --out PNGDIR -n 4 [--seed 0]

**pga** data sets (Fig. 5): each sample's scene is made again from the data set's seed (and checked against
the stored network input), then one row per tile: the depth image with the tile's box; the network input
(``tiles``, 32x32); the tile's contour pixels (depth-gradient magnitude above the threshold, computed as the
rule does) coloured by gradient orientation, with arrows; the antipodal couples of ``pga_rule.find_couples``
joined by black lines, with the label and couple count. Half the picked tiles are positive when possible.

**contacts** data sets (Fig. 6): one picture per cloud, from the stored arrays: the single-view cloud in 3-D
(grey) with its positive points in red, and a top view coloured by width class.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from cell.errors import CellError
from perception.dataset import open_dataset


def _pick(labels: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` indices, half of them positive where possible, in random order."""
    pos, neg = np.flatnonzero(labels > 0), np.flatnonzero(labels == 0)
    k = min(len(pos), (n + 1) // 2)
    k_neg = min(len(neg), n - k)
    k = min(len(pos), n - k_neg)
    chosen = np.concatenate([rng.choice(pos, k, replace=False) if k else np.zeros(0, np.int64),
                             rng.choice(neg, k_neg, replace=False) if k_neg else np.zeros(0, np.int64)])
    return rng.permutation(chosen.astype(np.int64))


def _gradients(depth: np.ndarray, intrinsics) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(magnitude, gx, gy) of the depth gradient in m/m, as ``pga_rule.find_couples`` computes it."""
    import cv2

    from perception import pga_rule as pr

    valid = np.isfinite(depth) & (depth > 0)
    filled = pr.fill_invalid(depth.astype(np.float32), valid)
    z = np.maximum(filled, 1e-3)
    smooth = cv2.GaussianBlur(filled, (0, 0), pr.GRADIENT_SIGMA_PX)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=pr.SOBEL_KSIZE, scale=pr.SOBEL_SCALE) * (intrinsics.fx / z)
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=pr.SOBEL_KSIZE, scale=pr.SOBEL_SCALE) * (intrinsics.fy / z)
    return np.hypot(gx, gy), gx, gy


def pga_pictures(dset, out: Path, n: int, rng: np.random.Generator) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    from perception.cloud import bin_only_depth
    from perception.pga_rule import find_couples, make_tiles, tile_input, union_box
    from sim_backend.datagen import DatagenSpec, replay_scene

    spec = DatagenSpec.from_dict(dict(dset.manifest["config"], scenes=dset.manifest["scenes_requested"]))
    cfg = spec.cell_config()
    pcfg = cfg.perception
    first = dset.load(0)
    picks = _pick(first["label"], n, rng)
    paths = []
    for j, i in enumerate(picks):
        sid, tix = int(first["scene_id"][i]), int(first["tile_index"][i])
        r0, r1, c0, c1 = (int(v) for v in first["tile_box"][i])
        cap, noisy = replay_scene(spec, sid)
        label_depth = cap.depth if spec.labels_from == "clean" else noisy
        label_depth = bin_only_depth(label_depth, cap.intrinsics, cap.T_base_camera, cfg.bin.geometry())
        from cell.types import PGATile

        tile = PGATile(index=tix, row0=r0, col0=c0, row1=r1, col1=c1, score=0.0)
        net_depth = bin_only_depth(noisy, cap.intrinsics, cap.T_base_camera, cfg.bin.geometry())
        same = bool(np.array_equal(tile_input(net_depth, tile, pcfg.tile_pixels), first["tiles"][i]))
        couples = find_couples(label_depth, cap.intrinsics, pcfg, cfg.gripper.max_width, box=(r0, r1, c0, c1))
        mag, gx, gy = _gradients(label_depth, cap.intrinsics)
        sub = label_depth[r0:r1, c0:c1]
        contour = mag[r0:r1, c0:c1] > pcfg.gradient_threshold
        ang = np.arctan2(gy[r0:r1, c0:c1], gx[r0:r1, c0:c1])

        fig, ax = plt.subplots(1, 4, figsize=(16, 4.3))
        # Nearer is brighter; a fixed 10 cm window around the tile's median depth.
        med = float(np.median(sub[sub > 0])) if np.any(sub > 0) else 1.0
        win = dict(cmap="gray_r", vmin=med - 0.08, vmax=med + 0.02)
        br0, br1, bc0, bc1 = union_box(make_tiles(cap.intrinsics, cap.T_base_camera, cfg.bin.geometry(), pcfg))
        view = np.where(noisy > 0, noisy, np.nan)[br0:br1, bc0:bc1]
        ax[0].imshow(view, cmap="viridis_r", vmin=np.nanpercentile(view, 1), vmax=np.nanpercentile(view, 99.5))
        ax[0].add_patch(Rectangle((c0 - bc0, r0 - br0), c1 - c0, r1 - r0, fill=False, ec="red", lw=2))
        ax[0].set_title(f"scene {sid}: bin depth (noisy), tile {tix}")
        ax[1].imshow(first["tiles"][i], cmap="gray_r", vmin=-2, vmax=0.5)
        ax[1].set_title(f"network input {pcfg.tile_pixels}x{pcfg.tile_pixels}" + ("" if same else " (MISMATCH)"))
        ax[2].imshow(sub, **win)
        col = np.where(contour, ang, np.nan)
        ax[2].imshow(col, cmap="hsv", vmin=-np.pi, vmax=np.pi, interpolation="nearest")
        rr, cc = np.nonzero(contour)
        step = max(1, len(rr) // 120)
        ax[2].quiver(cc[::step], rr[::step], gx[r0:r1, c0:c1][rr, cc][::step], -gy[r0:r1, c0:c1][rr, cc][::step],
                     color="black", scale=40, width=0.004)
        ax[2].set_title("contours, gradient orientation")
        ax[3].imshow(sub, **win)
        for (a_r, a_c), (b_r, b_c) in zip(couples.p1, couples.p2):
            ax[3].plot([a_c - c0, b_c - c0], [a_r - r0, b_r - r0], "k-", lw=0.7)
        if len(couples):
            ends = np.vstack([couples.p1, couples.p2])
            ax[3].plot(ends[:, 1] - c0, ends[:, 0] - r0, "r.", ms=3)
        ax[3].set_xlim(-0.5, c1 - c0 - 0.5)
        ax[3].set_ylim(r1 - r0 - 0.5, -0.5)
        lab = int(first["label"][i])
        ax[3].set_title(f"{len(couples)} antipodal couples -> {'PGA (1)' if lab else 'not a PGA (0)'}"
                        f" [stored {int(first['n_couples'][i])}]")
        for a in ax:
            a.set_xticks([])
            a.set_yticks([])
        fig.tight_layout()
        path = out / f"pga_{j:02d}_scene{sid:05d}_tile{tix:02d}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
        if not same:
            print(f"warning: scene {sid} tile {tix}: the regenerated network input differs from the stored one "
                  "(another pybullet version?)", file=sys.stderr)
    return paths


def contact_pictures(dset, out: Path, n: int, rng: np.random.Generator) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = dset.load(0)
    n_clouds = first["labels"].shape[0]
    has_pos = (first["labels"] > 0).any(axis=1).astype(np.uint8)
    picks = _pick(has_pos, min(n, n_clouds), rng)
    paths = []
    for j, i in enumerate(picks):
        m = first["mask"][i]
        P = first["points"][i][m]
        lab = first["labels"][i][m] > 0
        wc = first["width_class"][i][m]
        fig = plt.figure(figsize=(11, 5))
        a3 = fig.add_subplot(1, 2, 1, projection="3d")
        a3.scatter(P[~lab, 0], P[~lab, 1], P[~lab, 2], s=1, c="0.6")
        a3.scatter(P[lab, 0], P[lab, 1], P[lab, 2], s=3, c="red")
        a3.set_title(f"scene {int(first['scene_id'][i])} tile {int(first['tile_index'][i])}: "
                     f"{int(lab.sum())}/{len(P)} positive ({lab.mean():.1%})")
        a3.set_xlabel("x")
        a3.set_ylabel("y")
        a3.set_zlabel("z")
        a2 = fig.add_subplot(1, 2, 2)
        a2.scatter(P[~lab, 0], P[~lab, 1], s=2, c="0.75")
        sc = a2.scatter(P[lab, 0], P[lab, 1], s=5, c=wc[lab], cmap="viridis", vmin=0, vmax=9)
        fig.colorbar(sc, ax=a2, label="width class")
        a2.set_aspect("equal")
        a2.set_title("top view, positives by width class")
        fig.tight_layout()
        path = out / f"contacts_{j:02d}_scene{int(first['scene_id'][i]):05d}_tile{int(first['tile_index'][i]):02d}.png"
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_backend.datagen_pictures",
                                description="Fig. 5 / Fig. 6-like PNG pictures of a few samples of a data set")
    p.add_argument("dataset", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("-n", type=int, default=4, help="samples to draw")
    p.add_argument("--seed", type=int, default=0, help="which samples are picked")
    a = p.parse_args(argv)
    try:
        dset = open_dataset(a.dataset)
        if not len(dset):
            raise CellError(f"{a.dataset} has no finished shard yet")
        if dset.kind not in ("pga", "contacts"):
            raise CellError(f"{a.dataset} holds a {dset.kind!r} data set; pictures are drawn of pga and contacts "
                            "data sets only (an outcomes data set's arrays are read with perception.dataset)")
        a.out.mkdir(parents=True, exist_ok=True)
        rng = np.random.default_rng(a.seed)
        fn = pga_pictures if dset.kind == "pga" else contact_pictures
        paths = fn(dset, a.out, a.n, rng)
    except CellError as err:
        print(f"datagen_pictures: {err}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
