"""The learned two-step planner: PGAs-Net ranks the bin's tiles, O-PointNet finds contacts in the top ones.

Step 1: the bin's 60 tiles (``perception.pga_rule.make_tiles``) of the bin-only depth image, each made into the
network input by ``pga_rule.tile_input`` exactly as in training, are scored by PGAs-Net in one batch; the
top-k tiles with confidence >= 0.5 go on. Step 2: each tile's single-view cloud (``perception.cloud.tile_cloud``,
the outlier filter included) is resampled to ``perception.cloud_points`` points by farthest-point sampling,
turned into features by ``o_pointnet.point_features`` and scored by O-PointNet (both tiles in one batch).
Points with score > ``perception.score_threshold`` become grasps by eqs. (1)-(4): ``p`` the point, ``w`` the
upper edge of its best width class (the paper takes the centre; a too-narrow opening lands a finger on the
object), ``b`` the inward surface normal of the cloud tilted toward horizontal within its friction cone
(:func:`planning.grasps.flattest_baseline`), ``a`` from (3)-(4). With ``perception.refine_learned`` (the
default) each grasp's pose is then corrected from the depth image (:mod:`planning.refine`): pads below the rim
instead of on it, closing across the object, the opening at least the measured rim-to-rim width.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from cell.config import CellConfig
from cell.errors import InputError
from cell.types import BinGeometry, ContactStage, PGAStage, PGATile, PlanResult, RGBDFrame
from planning.grasps import flattest_baseline, reconstruct
from planning.planner import bin_cloud_stage, plan_in_two_steps
from planning.refine import refine_contacts

ROOT = Path(__file__).resolve().parents[1]
#: Refined grasps kept per plan (the highest; see :func:`planning.refine.refine_contacts`).
REFINE_KEEP = 50


def model_path(p: str) -> Path:
    """Model paths in the config are relative to the project's root (where ``perception/models`` is)."""
    path = Path(p)
    return path if path.is_absolute() else ROOT / path


def resample(n_points: int, points: np.ndarray) -> np.ndarray:
    """Indices of ``n_points`` of ``points``: farthest-point samples, or every point then repeats if fewer."""
    import fpsample

    m = len(points)
    if m >= n_points:
        return np.asarray(fpsample.bucket_fps_kdline_sampling(points.astype(np.float32), n_points, h=5,
                                                              start_idx=0), dtype=np.int64)
    return np.concatenate([np.arange(m), np.arange(n_points - m) % m]).astype(np.int64)


class LearnedPlanner:
    """``use_pga=False`` is the paper's ablation without step 1: O-PointNet on the whole bin's cloud."""

    name = "learned"

    def __init__(self, cfg: CellConfig, device: str | None = None, use_pga: bool = True):
        from perception.weights import load_weights

        self.cfg = cfg
        self.use_pga = use_pga
        if not use_pga:
            self.name = "learned-nopga"
        pc = cfg.perception
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.pga_net, self.pga_meta = load_weights(model_path(pc.pga_model), "pgas_net",
                                                   expect={"tile_pixels": pc.tile_pixels}, device=self.device)
        self.contact_net, self.contact_meta = load_weights(model_path(pc.contact_model), "o_pointnet",
                                                           device=self.device)
        self.w_max = float(self.contact_meta.get("w_max", cfg.gripper.max_width))
        self.last_select_s = 0.0

    # -- step 1 ---------------------------------------------------------------------------------------------
    def find_pgas(self, frame: RGBDFrame, bin: BinGeometry) -> PGAStage:
        from perception import cloud, pga_rule
        from perception.pgas_net import check_tiles

        pc = self.cfg.perception
        done, bin_points, cloud_s = bin_cloud_stage(frame, bin)
        if done is not None:
            return done
        t0 = time.perf_counter()
        if not self.use_pga:
            r0, r1, c0, c1 = cloud.bin_pixel_box(frame.intrinsics, frame.T_base_camera, bin)
            whole = PGATile(index=-1, row0=r0, col0=c0, row1=r1, col1=c1, score=1.0)
            return PGAStage((whole,), (whole,), bin_points, cloud_s=cloud_s, pga_s=time.perf_counter() - t0)
        tiles = pga_rule.make_tiles(frame.intrinsics, frame.T_base_camera, bin, pc)
        depth = cloud.bin_only_depth(frame.depth, frame.intrinsics, frame.T_base_camera, bin)
        x = check_tiles(np.stack([pga_rule.tile_input(depth, t, pc.tile_pixels) for t in tiles]), pc.tile_pixels)
        with torch.inference_mode():
            conf = torch.sigmoid(self.pga_net(x.to(self.device))).cpu().numpy()
        scored = tuple(PGATile(t.index, t.row0, t.col0, t.row1, t.col1, float(c)) for t, c in zip(tiles, conf))
        ranked = sorted((t for t in scored if t.score >= 0.5), key=lambda t: (-t.score, t.index))
        selected = tuple(ranked[: pc.top_k])
        reason = "" if selected else f"no potential grasp area: PGAs-Net scores every tile below 0.5 " \
                                     f"(best {max(conf):.2f})"
        return PGAStage(scored, selected, bin_points, cloud_s=cloud_s, pga_s=time.perf_counter() - t0,
                        reason=reason)

    # -- step 2 ---------------------------------------------------------------------------------------------
    def detect_contacts(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage) -> ContactStage:
        from perception import cloud
        from perception.o_pointnet import check_cloud, point_features, width_centres

        pc = self.cfg.perception
        t0 = time.perf_counter()
        if not pgas.selected:
            return ContactStage((), reason=pgas.reason or "no potential grasp area selected")
        batch, clouds, sparse = [], [], []
        for tile in pgas.selected:
            try:
                tc = cloud.tile_cloud(frame, tile, bin, pc)
            except InputError:
                sparse.append(tile.index)
                continue
            idx = resample(pc.cloud_points, np.asarray(tc.points))
            pts, nrm = np.asarray(tc.points)[idx], np.asarray(tc.normals)[idx]
            batch.append(point_features(pts, nrm, bin.floor_z))
            clouds.append((tile.index, pts, nrm))
        if not batch:
            return ContactStage((), contacts_s=time.perf_counter() - t0,
                                reason=f"tiles {sparse} had too few points for O-PointNet")
        x = check_cloud(np.stack(batch), self.contact_net.in_features)
        with torch.inference_mode():
            s, w = self.contact_net(x.to(self.device))
            score = torch.sigmoid(s).cpu().numpy()
            wcls = w.argmax(-1).cpu().numpy()
        contacts_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        # The upper edge of the predicted width class: an opening a little too wide still closes on the
        # object, one too narrow lands a finger on it.
        centres = (width_centres(self.w_max, self.contact_net.n_width_bins)
                   + 0.5 * self.w_max / self.contact_net.n_width_bins)
        rows: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        seen: set[tuple[int, ...]] = set()
        for k, (index, pts, nrm) in enumerate(clouds):
            pos = np.flatnonzero(score[k] > pc.score_threshold)
            # Resampling repeats points of sparse clouds (and tiles overlap): one grasp per distinct point.
            uniq = []
            for i in pos:
                key = tuple(np.round(pts[i] / 1e-4).astype(int))
                if key not in seen:
                    seen.add(key)
                    uniq.append(i)
            if uniq:
                rows.append((pts[uniq], -nrm[uniq], centres[wcls[k][uniq]], score[k][uniq],
                             np.full(len(uniq), index)))
        grasps: tuple = ()
        if rows:
            P, inward, W, S, T = (np.concatenate(c) for c in zip(*rows))
            if pc.refine_learned:
                # Only as many as the selection can use: it ranks by height and tries a few.
                ref = refine_contacts(P, W, pgas.bin_points, bin.floor_z, self.cfg.gripper, keep=REFINE_KEEP)
                grasps = reconstruct(ref.contacts, ref.baselines, ref.widths, S[ref.rows], tile_index=T[ref.rows])
            else:
                grasps = reconstruct(P, flattest_baseline(inward, pc.friction), W, S, tile_index=T)
        self.last_select_s = time.perf_counter() - t1
        reason = ""
        if not grasps:
            reason = f"O-PointNet found no contact above {pc.score_threshold} with a usable baseline in tiles " \
                     f"{[t.index for t in pgas.selected]}"
        return ContactStage(tuple(grasps), contacts_s=contacts_s, reason=reason)

    def plan(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
        return plan_in_two_steps(self, self.cfg, frame, bin)
