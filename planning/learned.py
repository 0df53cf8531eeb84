"""The learned two-step planner: PGAs-Net ranks the bin's tiles, O-PointNet finds contacts in the top ones.

Step 1: the bin's 60 tiles (``perception.pga_rule.make_tiles``) of the bin-only depth image, each made into the
network input by ``pga_rule.tile_input`` exactly as in training, are scored by PGAs-Net in one batch; the
top-k tiles with confidence >= 0.5 go on. Step 2: each tile's single-view cloud (``perception.cloud.tile_cloud``,
the outlier filter included) is resampled to ``perception.cloud_points`` points by farthest-point sampling,
turned into features by ``o_pointnet.point_features`` and scored by O-PointNet (both tiles in one batch).
Points with score > ``perception.score_threshold`` (the positives) become grasps in one of two ways:

- ``perception.refine_learned`` (the default): the **rim couples near the positives**. A positive point says
  that a valid contact lies within the labels' radius (eq. 5, 5 mm) of it. The rims of the depth image within
  that radius of a positive are paired into antipodal couples by the rule of
  :mod:`perception.edge_contacts` (friction cones, 70-110 degree baseline, solid between the pads, room for
  the finger tips below the rim): pads below the rim, closing across the object, the opening the measured
  width. A grasp's score is the lower of its two contacts' nearest positive scores. The network decides
  *where* to grasp; the depth image gives the pose, which the single view shows better than one point's
  normal does (README, *Training*: on the Table I benchmark the literal pose below picked 47.5 % of its attempts
  on 30 rounds, the rim couples 79.0 % on 100).
- otherwise the paper's eqs. (1)-(4) at each positive point: ``p`` the point, ``w`` the upper edge of its best
  width class (the paper takes the centre; a too-narrow opening lands a finger on the object), ``b`` the inward
  surface normal of the cloud tilted toward horizontal within its friction cone
  (:func:`planning.grasps.flattest_baseline`), ``a`` from (3)-(4).

With ``perception.next_pgas`` (the default), when none of the grasps from the top-k PGAs lies in the approach
region and passes the swept-gripper check, the next k tiles of PGAs-Net's ranking (score >= 0.5) are searched,
and so on: the best two areas of a bin can hold nothing the gripper can take while other objects can be taken.
Then two last searches before "no grasp", each named in the cycle's reason: the geometric rule's rim couples in
every tile (``perception.fallback_rims``), and the relaxed limits (``perception.fallback_relaxed``): those rim
couples with the swept-gripper check alone deciding the fingers' room, then tilted about their baseline, then
both with the pads opened wider for the approach. What is
left in a bin at the end of a round is mostly a small or thin object beside a wall or in a corner, which the
rule's cautious pad columns refuse although the gripper's own boxes fit (``docs/benchmarks.md``).
"""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from scipy.spatial import cKDTree

from cell.config import CellConfig, PerceptionConfig
from cell.errors import InputError
from cell.types import BinGeometry, ContactStage, Grasp, PGAStage, PGATile, PlanResult, RGBDFrame
from planning.grasps import flattest_baseline, grasp_key, reconstruct, tilted_about_baseline, tilted_keeping_tips
from planning.selection import Repeats, select
from planning.stages import bin_cloud_stage, plan_in_two_steps

ROOT = Path(__file__).resolve().parents[1]
#: Approach tilts (degrees, each way about the baseline) of the relaxed search, smallest first.
RELAXED_TILTS_DEG = (10.0, 20.0)


class _Scored(NamedTuple):
    """One tile's O-PointNet input cloud (resampled points, normals) and its outputs per point."""

    tile: PGATile
    points: np.ndarray
    normals: np.ndarray
    scores: np.ndarray
    width_classes: np.ndarray


def model_path(p: str) -> Path:
    """A relative model path (the defaults, or a config built in code) is relative to the project's root (where
    ``perception/models`` is); :func:`cell.config.load_config` has already made a config file's own paths
    absolute (relative to the file)."""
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
        self.pga_net, self.pga_meta = load_weights(model_path(pc.pga_model), "pgas_net", field="perception.pga_model",
                                                   expect={"tile_pixels": pc.tile_pixels}, device=self.device)
        self.contact_net, self.contact_meta = load_weights(model_path(pc.contact_model), "o_pointnet", field="perception.contact_model",
                                                           device=self.device)
        # PGAs-Net's 5x5 convolution is its cost: channels-last runs it ~40 % faster on CPU (same logits to
        # ~1e-5, float sums in another order).
        self.pga_net = self.pga_net.to(memory_format=torch.channels_last)
        self.w_max = float(self.contact_meta.get("w_max", cfg.gripper.max_width))
        self.quality_net = None
        if pc.ranking == "outcome":
            self.quality_net, self.quality_meta = load_weights(model_path(pc.quality_model), "grasp_quality",
                                                               field="perception.quality_model", device=self.device)

    def warm_up(self) -> None:
        """Pay before the first cycle for what its plan would otherwise pay: importing the perception modules
        (open3d, the rim search) and the networks' first passes (torch prepares its kernels per input shape on
        first use): PGAs-Net on a batch of the bin's tiles, O-PointNet on batches of 1 to ``top_k`` clouds of
        ``cloud_points`` points. The inputs are made up, not a frame's; the networks keep no state between
        passes, so every later plan gives the same result as without the warm-up."""
        from perception import cloud, contact_labels, contacts_rule, edge_contacts, pga_rule  # noqa: F401
        from perception.o_pointnet import check_cloud, point_features
        from perception.pgas_net import check_tiles

        pc = self.cfg.perception
        tiles = np.zeros((pc.tiles_x * pc.tiles_y, 1, pc.tile_pixels, pc.tile_pixels), dtype=np.float32)
        # A small grid, tilted so that no two points are equally far from the first (farthest-point sampling).
        n = pc.cloud_points
        u = np.arange(n, dtype=np.float64)
        pts = np.column_stack([0.001 * (u % 32), 0.001 * (u // 32), 0.0001 * u])
        nrm = np.tile([0.0, 0.0, 1.0], (n, 1))
        idx = resample(n, pts)
        feats = point_features(pts[idx], nrm[idx], 0.0)
        with torch.inference_mode():
            x = check_tiles(tiles, pc.tile_pixels).to(self.device).contiguous(memory_format=torch.channels_last)
            self.pga_net(x)
            for b in range(1, max(1, pc.top_k) + 1):
                self.contact_net(check_cloud(np.stack([feats] * b), self.contact_net.in_features).to(self.device))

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
        depth = cloud.bin_only_depth(frame.depth, frame.intrinsics, frame.T_base_camera, bin,
                                     box=pga_rule.union_box(tiles))   # PGAs-Net reads the tiles only
        x = check_tiles(np.stack([pga_rule.tile_input(depth, t, pc.tile_pixels) for t in tiles]), pc.tile_pixels)
        with torch.inference_mode():
            x = x.to(self.device).contiguous(memory_format=torch.channels_last)
            conf = torch.sigmoid(self.pga_net(x)).cpu().numpy()
        scored = tuple(PGATile(t.index, t.row0, t.col0, t.row1, t.col1, float(c)) for t, c in zip(tiles, conf))
        ranked = sorted((t for t in scored if t.score >= 0.5), key=lambda t: (-t.score, t.index))
        selected = tuple(ranked[: pc.top_k])
        reason = "" if selected else f"no potential grasp area: PGAs-Net scores every tile below 0.5 " \
                                     f"(best {max(conf):.2f})"
        return PGAStage(scored, selected, bin_points, cloud_s=cloud_s, pga_s=time.perf_counter() - t0,
                        reason=reason)

    # -- step 2 ---------------------------------------------------------------------------------------------
    def _score(self, frame: RGBDFrame, bin: BinGeometry, tiles) -> tuple[list[_Scored], list[int]]:
        """O-PointNet on the tiles' clouds (one batch): per tile its resampled cloud, normals, point scores and
        width classes; and the tiles too sparse to score."""
        from perception import cloud
        from perception.o_pointnet import check_cloud, point_features

        pc = self.cfg.perception
        batch, clouds, sparse = [], [], []
        for tile in tiles:
            try:
                tc = cloud.tile_cloud(frame, tile, bin, pc)
            except InputError:
                sparse.append(tile.index)
                continue
            idx = resample(pc.cloud_points, np.asarray(tc.points))
            pts, nrm = np.asarray(tc.points)[idx], np.asarray(tc.normals)[idx]
            batch.append(point_features(pts, nrm, bin.floor_z))
            clouds.append((tile, pts, nrm))
        if not batch:
            return [], sparse
        x = check_cloud(np.stack(batch), self.contact_net.in_features)
        with torch.inference_mode():
            s, w = self.contact_net(x.to(self.device))
            score = torch.sigmoid(s).cpu().numpy()
            wcls = w.argmax(-1).cpu().numpy()
        return [_Scored(t, p, n, score[k], wcls[k]) for k, (t, p, n) in enumerate(clouds)], sparse

    def _grasps(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage, scored: list[_Scored]) -> list[Grasp]:
        """Grasps from the positive points of scored tiles: rim couples near them (``refine_learned``) or the
        paper's eqs. (1)-(4) at each point."""
        from perception.contact_labels import LABEL_RADIUS
        from perception.edge_contacts import find_edge_contacts, rim_radius_px
        from perception.o_pointnet import width_centres

        pc = self.cfg.perception
        pos = []  # per tile, its positive points only
        for s in scored:
            m = s.scores > pc.score_threshold
            if m.any():
                pos.append(_Scored(s.tile, s.points[m], s.normals[m], s.scores[m], s.width_classes[m]))
        if not pos:
            return []
        if pc.refine_learned:
            # A positive point says a valid contact lies within the labels' radius (eq. 5): the rims there.
            P = np.concatenate([p.points for p in pos])
            S = np.concatenate([p.scores for p in pos])
            tree = cKDTree(P[:, :2])
            tiles = [p.tile for p in pos]
            if tiles[0].index < 0:  # the ablation's whole-bin cloud: its rims are paired tile by tile
                from perception.pga_rule import make_tiles

                tiles = list(make_tiles(frame.intrinsics, frame.T_base_camera, bin, pc))
            out: list[Grasp] = []
            seen: set[tuple[int, ...]] = set()
            rim_px = rim_radius_px(frame)
            for tile in tiles:
                cs = find_edge_contacts(frame, tile, pgas.bin_points, bin, pc, self.cfg.gripper, near=P,
                                        near_radius=LABEL_RADIUS, rim_px=rim_px, max_width=pc.max_grasp_width)
                if len(cs.points) == 0:
                    continue
                _, i = tree.query(cs.points[:, :2])
                _, j = tree.query(cs.partners[:, :2])
                for g in reconstruct(cs.points, cs.baselines, cs.widths, np.minimum(S[i], S[j]),
                                     tile_index=tile.index):
                    key = grasp_key(g)  # overlapping tiles find the same couples: keep each once
                    if key not in seen:
                        seen.add(key)
                        out.append(g)
            return out
        # The upper edge of the predicted width class: an opening a little too wide still closes on the
        # object, one too narrow lands a finger on it.
        edges = (width_centres(self.w_max, self.contact_net.n_width_bins)
                 + 0.5 * self.w_max / self.contact_net.n_width_bins)
        rows = []
        seen: set[tuple[int, ...]] = set()
        for tile, pts, nrm, sc, wc in pos:
            # Resampling repeats points of sparse clouds (and tiles overlap): one grasp per distinct point.
            uniq = []
            for i, p in enumerate(pts):
                key = tuple(np.round(p / 1e-4).astype(int))
                if key not in seen:
                    seen.add(key)
                    uniq.append(i)
            if uniq:
                rows.append((pts[uniq], -nrm[uniq], edges[wc[uniq]], sc[uniq], np.full(len(uniq), tile.index)))
        P, inward, W, S, T = (np.concatenate(c) for c in zip(*rows))
        return list(reconstruct(P, flattest_baseline(inward, pc.friction), W, S, tile_index=T))

    def _groups(self, pgas: PGAStage) -> list[tuple[PGATile, ...]]:
        """The selected PGAs, then (with ``perception.next_pgas``) the further tiles PGAs-Net scores >= 0.5, best
        first, ``top_k`` at a time."""
        groups = [pgas.selected]
        if self.cfg.perception.next_pgas and self.use_pga:
            chosen = {t.index for t in pgas.selected}
            rest = sorted((t for t in pgas.tiles if t.score >= 0.5 and t.index not in chosen),
                          key=lambda t: (-t.score, t.index))
            k = self.cfg.perception.top_k
            groups += [tuple(rest[i:i + k]) for i in range(0, len(rest), k)]
        return groups

    def detect_contacts(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage,
                        repeats: Repeats | None = None) -> ContactStage:
        """O-PointNet on the selected PGAs and the grasps its positive points make. When none of them is inside
        the approach region and clear of the swept-gripper check, the next PGAs are searched (``next_pgas``):
        a bin whose best two areas hold nothing the gripper can take still has other objects. A grasp that is one
        of ``repeats`` (the tree's failed-grasp memory) does not count as clear: the search goes on past it; nor
        does one the memory puts last (near a failed grasp): the search goes on for another object's, and keeps
        it for when none is found.
        ``contacts_s`` is O-PointNet's time; ``grasps_s`` the rest of step 2 (grasps from the positive points,
        the search for a clear one)."""
        pc = self.cfg.perception
        if not pgas.selected:
            return ContactStage((), reason=pgas.reason or "no potential grasp area selected")
        t0 = time.perf_counter()
        net_s = 0.0
        grasps: list[Grasp] = []
        searched: list[int] = []
        sparse: list[int] = []
        groups = self._groups(pgas)
        clear = deferred = False
        later: dict[int, _Scored] | None = None
        for n, group in enumerate(groups):
            t1 = time.perf_counter()
            if n == 0:
                scored, thin = self._score(frame, bin, group)
            else:
                if later is None:
                    # The top PGAs gave no clear grasp: O-PointNet scores all further PGAs in one batch (one
                    # forward pass costs far less than one per group); they are still searched group by group.
                    rest = [t for g in groups[1:] for t in g]
                    all_scored, _ = self._score(frame, bin, rest)
                    later = {s.tile.index: s for s in all_scored}
                scored = [later[t.index] for t in group if t.index in later]
                thin = [t.index for t in group if t.index not in later]
            net_s += time.perf_counter() - t1
            searched += [t.index for t in group]
            sparse += thin
            found = self._grasps(frame, bin, pgas, scored)
            grasps += found
            first = self._first_clear(found, pgas, bin, repeats)
            if first is not None and not (repeats and repeats.defers(first)):
                clear = True
                break
            # Only grasps near a failed one (tried last): the search goes on for another object's.
            deferred = deferred or first is not None
        clear = clear or deferred
        steps = [f"top {len(pgas.selected)} PGAs"]
        if len(searched) > len(pgas.selected):
            steps.append(f"{len(searched) - len(pgas.selected)} further PGAs")
        if not clear and pc.fallback_rims and self.use_pga:
            more = self._rims_everywhere(frame, bin, pgas, repeats)
            steps.append(f"rim couples without O-PointNet in {len(more[1])} tiles"
                         + ("" if more[0] else " (none clear)"))
            grasps += more[0]
            if not more[0] and pc.fallback_relaxed:
                relaxed, relaxed_steps = self._relaxed_everywhere(frame, bin, pgas, repeats)
                steps += relaxed_steps
                grasps += relaxed
        keep_order = False
        if self.quality_net is not None and grasps:
            grasps = list(self.rank_by_quality(grasps, pgas.bin_points, bin))
            keep_order = True
        grasps_s = time.perf_counter() - t0 - net_s
        reason = ""
        if not grasps:
            reason = f"O-PointNet found no contact above {pc.score_threshold} that makes a grasp in tiles {searched}"
            if sparse:
                reason += f" (tiles {sparse} had too few points)"
            if len(steps) > 1:
                reason += f"; searched: {', '.join(steps)}"
        return ContactStage(tuple(grasps), contacts_s=net_s, reason=reason, searched=tuple(searched),
                            steps=tuple(steps), grasps_s=grasps_s, keep_order=keep_order)

    def quality(self, grasps, bin_points: np.ndarray, bin: BinGeometry) -> np.ndarray:
        """The grasp-quality model's probability that each grasp holds (``perception.ranking = "outcome"``)."""
        from perception.grasp_quality import LOCAL_RADIUS, QUALITY_POINTS, grasp_inputs

        meta = self.quality_meta
        pts, sc = grasp_inputs(bin_points, grasps, bin.floor_z, float(meta.get("w_max", self.w_max)),
                               int(meta.get("n_points", QUALITY_POINTS)), float(meta.get("radius", LOCAL_RADIUS)))
        with torch.inference_mode():
            logits = self.quality_net(torch.from_numpy(pts).to(self.device), torch.from_numpy(sc).to(self.device))
        return torch.sigmoid(logits).cpu().numpy()

    def rank_by_quality(self, grasps, bin_points: np.ndarray, bin: BinGeometry) -> tuple[Grasp, ...]:
        """``grasps`` best first by :meth:`quality`, the highest first among equal ones; only those inside the
        approach region are scored (the rest cannot be selected and follow, highest first)."""
        from perception.grasp_quality import rank_by_quality
        from planning.selection import in_approach_region, rank_by_height

        inside, outside = [], []
        for g in grasps:
            (inside if in_approach_region(g, bin) else outside).append(g)
        ranked = rank_by_quality(inside, self.quality(inside, bin_points, bin)) if inside else ()
        return (*ranked, *rank_by_height(outside))

    def _first_clear(self, grasps, pgas: PGAStage, bin: BinGeometry, repeats: Repeats | None = None
                     ) -> Grasp | None:
        """The first grasp of ``grasps`` the selection pipeline (:func:`planning.selection.select`) leaves."""
        kept = select(grasps, pgas.bin_points, bin, self.cfg.gripper, 1, repeats=repeats).grasps
        return kept[0] if kept else None

    def _any_clear(self, grasps, pgas: PGAStage, bin: BinGeometry, repeats: Repeats | None = None) -> bool:
        """Whether the selection pipeline (:func:`planning.selection.select`) leaves a grasp of ``grasps``."""
        return self._first_clear(grasps, pgas, bin, repeats) is not None

    def _rims_everywhere(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage, repeats: Repeats | None = None
                         ) -> tuple[list[Grasp], list[int]]:
        """The last search before "no grasp" (``perception.fallback_rims``): the geometric rule's rim couples,
        without O-PointNet's restriction, in every tile, best PGAs-Net score first, ``top_k`` tiles at a time,
        until one group gives a grasp clear for the gripper. Returns (its grasps, the tiles searched)."""
        from perception.edge_contacts import rim_radius_px

        pc = self.cfg.perception
        order = sorted(pgas.tiles, key=lambda t: (-t.score, t.index))
        rim_px = rim_radius_px(frame)
        seen: set[tuple[int, ...]] = set()
        searched: list[int] = []
        for i in range(0, len(order), pc.top_k):
            group = order[i:i + pc.top_k]
            searched += [tile.index for tile in group]
            found = self._rim_couples(frame, bin, pgas, group, rim_px, seen, max_width=pc.max_grasp_width)
            if self._any_clear(found, pgas, bin, repeats):
                return found, searched
        return [], searched

    def _rim_couples(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage, tiles, rim_px: int,
                     seen: set[tuple[int, ...]], perception: PerceptionConfig | None = None, **rule) -> list[Grasp]:
        """The geometric rule's rim couples of ``tiles`` (without O-PointNet) as grasps, each once: ``seen``
        holds the keys (:func:`planning.grasps.grasp_key`) of those already found and is added to. ``rule``:
        options of :func:`perception.edge_contacts.find_edge_contacts` (``max_width``, ``pad_columns``);
        ``perception``: the rule's settings, when not the cell's."""
        from perception.edge_contacts import find_edge_contacts

        pc = perception if perception is not None else self.cfg.perception
        found: list[Grasp] = []
        for tile in tiles:
            cs = find_edge_contacts(frame, tile, pgas.bin_points, bin, pc, self.cfg.gripper,
                                    rim_px=rim_px, **rule)
            for g in reconstruct(cs.points, cs.baselines, cs.widths, cs.scores, tile_index=tile.index):
                key = grasp_key(g)
                if key not in seen:
                    seen.add(key)
                    found.append(g)
        return found

    def _relaxed_everywhere(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage,
                            repeats: Repeats | None = None) -> tuple[list[Grasp], list[str]]:
        """The relaxed limits, after every other search (``perception.fallback_relaxed``): the rim couples of
        every tile once more, with the room for the fingers left to the swept-gripper check alone (no pad-column
        pre-check, :func:`perception.edge_contacts.find_edge_contacts`) and up to the gripper's whole stroke
        (not only ``perception.max_grasp_width``) and without the side-slope test (``perception.side_slope``: a
        grasp on a leaning side may still hold, where the alternative is none), then the same couples with the
        approach tilted about their baseline (:data:`RELAXED_TILTS_DEG`, :func:`planning.grasps.tilted_about_baseline`),
        then all of these again with the pads opened wider for the approach, each of
        ``perception.relaxed_clearances`` outside the contacts in turn (the opening at most the stroke): a couple on
        a part whose side bulges beyond its top edge lands a pad on it when the pads open only
        ``gripper.approach_clearance`` outside; then (``perception.relaxed_raise_tilts``) the tilted couples raised
        by as much as the tilt lowered their finger tips (:func:`planning.grasps.tilted_keeping_tips`: a couple
        placed just above the floor's margin puts a tilted finger's corner into the floor), at
        ``approach_clearance`` and then at each of ``relaxed_clearances``. Stops at the first of these that gives
        a clear grasp. Returns (the grasps, the searches made)."""
        from perception.edge_contacts import rim_radius_px
        from planning.selection import filter_approach_region

        pc = self.cfg.perception
        order = sorted(pgas.tiles, key=lambda t: (-t.score, t.index))
        found = self._rim_couples(frame, bin, pgas, order, rim_radius_px(frame), set(),
                                  perception=pc.model_copy(update={"side_slope": False}), pad_columns=False)
        steps = [f"rim couples of the whole stroke checked by the swept gripper alone in {len(pgas.tiles)} tiles"
                 + (", sides' lean not tested" if pc.side_slope else "")]
        if self._any_clear(found, pgas, bin, repeats):
            return found, steps
        inside = filter_approach_region(found, bin)
        tilts = [(deg, list(tilted_about_baseline(inside, deg))) for deg in RELAXED_TILTS_DEG]
        for deg, tilted in tilts:
            steps.append(f"those tilted {deg:g} deg about their baseline")
            if self._any_clear(tilted, pgas, bin, repeats):
                return tilted, steps
        wide = self._opened_clear([found] + [tilted for _deg, tilted in tilts], "all of those", steps, pgas, bin,
                                  repeats)
        if wide:
            return wide, steps
        if pc.relaxed_raise_tilts and tilts:
            gripper = self.cfg.gripper
            raised = [[r for r, t in zip(tilted_keeping_tips(inside, deg, gripper), tilted)
                       if r.contact[2] > t.contact[2] + 1e-6] for deg, tilted in tilts]  # those a tilt lowered
            steps.append("the tilted ones raised to keep their finger tips' height")
            for grasps in raised:
                if self._any_clear(grasps, pgas, bin, repeats):
                    return grasps, steps
            wide = self._opened_clear(raised, "those raised", steps, pgas, bin, repeats)
            if wide:
                return wide, steps
        steps[-1] += " (none clear)"
        return [], steps

    def _opened_clear(self, groups, which: str, steps: list[str], pgas: PGAStage, bin: BinGeometry,
                      repeats: Repeats | None) -> list[Grasp]:
        """The first of ``groups`` that gives a clear grasp with the pads opened each of
        ``perception.relaxed_clearances`` outside the contacts in turn (the opening at most the stroke), each
        opening named in ``steps`` (``which`` says of which couples); [] when none does."""
        gripper = self.cfg.gripper
        for c in sorted(self.cfg.perception.relaxed_clearances):
            steps.append(f"{which} with the pads opened {1000 * c:g} mm outside the contacts")
            for grasps in groups:
                wide = [replace(g, opening=gripper.pregrasp_opening(g.width, c)) for g in grasps]
                if self._any_clear(wide, pgas, bin, repeats):
                    return wide
        return []

    def plan(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
        return plan_in_two_steps(self, self.cfg, frame, bin)
