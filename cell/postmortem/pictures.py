"""Pictures of one cycle: the depth and colour images with the PGA tiles, their scores and the grasps drawn,
and the robot's TCP path."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cell.postmortem.cycle import frame_of, grasp_from_record, grasp_markers, tcp_path
from cell.postmortem.read import CycleLog, RunLog, run_config

__all__ = ["depth_colour_bar", "executed_and_first_choice", "path_markers", "tile_labels", "write_cycle_pictures"]


def _project(frame, pts_base: np.ndarray) -> np.ndarray | None:
    """Base-frame points -> (N, 2) pixels (u, v) on ``frame``'s image, or None when one is not in front."""
    T_cam_base = np.linalg.inv(frame.T_base_camera)
    p = pts_base @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    if np.any(p[:, 2] <= 1e-6):
        return None
    return np.stack(frame.intrinsics.project(p), axis=1)


def executed_and_first_choice(c: CycleLog):
    """(the grasp the cycle executed: its last attempt's, from /cycle/summary; the planner's first choice, from
    /planning/plan, or None when it is the same grasp)."""
    executed = grasp_from_record(c.summary.get("grasp"))
    plan = c.topic("/planning/plan")
    first = grasp_from_record(plan[-1].data.get("chosen")) if plan else None
    if executed is not None and first is not None and np.allclose(executed.contact, first.contact) and \
            abs(executed.width - first.width) < 1e-9:
        first = None
    return executed, first


def tile_labels(tiles: list[dict], font_h: int = 11, char_w: int = 7) -> list[tuple[dict, tuple[int, int, int, int]]]:
    """The tiles whose score is written and the text box (x0, y0, x1, y1) of each: selected tiles first, then
    PGAs by score; a label that would overlap one already placed is left out (tiles overlap, their centres
    crowd), so no two scores are drawn over each other."""
    order = sorted((t for t in tiles if t["is_pga"] or t["selected"]),
                   key=lambda t: (not t["selected"], -(t["score"] or 0.0)))
    placed: list[tuple[dict, tuple[int, int, int, int]]] = []
    for t in order:
        w = char_w * 4 + 4
        x0 = (t["col0"] + t["col1"]) // 2 - w // 2
        y0 = (t["row0"] + t["row1"]) // 2 - font_h // 2
        box = (x0, y0, x0 + w, y0 + font_h + 2)
        if any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for _t, b in placed):
            continue
        placed.append((t, box))
    return placed


def _draw_overlay(img: np.ndarray, c: CycleLog, frame) -> np.ndarray:
    """Tiles with scores, candidate grasps (orange, brighter = higher score), the grasp the cycle executed (green)
    and the planner's first choice when the cycle executed another one (white)."""
    import cv2

    out = img.copy()
    tiles = c.topic("/perception/pga_tiles")
    # Tiles overlap, so only PGAs are outlined (thin yellow; the selected ones thick green); scores are written
    # where they do not cover one another (tile_labels).
    listed = sorted(tiles[-1].data.get("tiles", []) if tiles else [], key=lambda t: t["selected"])
    for t in listed:
        if not (t["is_pga"] or t["selected"]):
            continue
        colour, th = ((60, 220, 60), 2) if t["selected"] else ((0, 200, 255), 1)
        cv2.rectangle(out, (t["col0"], t["row0"]), (t["col1"] - 1, t["row1"] - 1), colour, th)
    for t, (x0, y0, x1, y1) in tile_labels(listed):
        colour = (60, 220, 60) if t["selected"] else (0, 200, 255)
        cv2.rectangle(out, (x0, y0), (x1, y1), (0, 0, 0), -1)
        cv2.putText(out, f"{(t['score'] or 0):.2f}", (x0 + 2, y1 - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.36, colour, 1,
                    cv2.LINE_AA)
    for centre, b, w, score in grasp_markers(c):
        uv = _project(frame, np.stack([centre - w / 2 * b, centre + w / 2 * b]))
        if uv is None:
            continue
        shade = float(np.clip(score, 0, 1)) if np.isfinite(score) else 0.3
        colour = (0, int(80 + 100 * shade), 255)  # BGR orange
        cv2.line(out, tuple(int(v) for v in uv[0]), tuple(int(v) for v in uv[1]), colour, 1, cv2.LINE_AA)
    executed, first = executed_and_first_choice(c)
    for g, colour, label in ((first, (255, 255, 255), "first choice"), (executed, (40, 255, 40), "executed")):
        if g is None:
            continue
        uv = _project(frame, np.stack([g.contact, g.contact + g.width * g.baseline]))
        if uv is None:
            continue
        a, b = (tuple(int(v) for v in p) for p in uv)
        cv2.line(out, a, b, colour, 2, cv2.LINE_AA)
        for p in (a, b):
            cv2.circle(out, p, 5, colour, 2, cv2.LINE_AA)
        cv2.putText(out, f"{label} {g.width * 1000:.0f} mm", (a[0] + 8, a[1] - 8), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, colour, 1, cv2.LINE_AA)
    cv2.putText(out, f"cycle {c.cycle}: {c.summary.get('kind')}", (8, out.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX,
                0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def depth_colour_bar(height: int, lo_m: float, hi_m: float, width: int = 70) -> np.ndarray:
    """A vertical colour bar for the depth picture (near at the top, as bright as on the image), labelled in m."""
    import cv2

    ramp = np.linspace(255, 0, height).astype(np.uint8)[:, None].repeat(18, axis=1)  # near (bright) on top
    bar = np.zeros((height, width, 3), np.uint8)
    bar[:, 4:22] = cv2.applyColorMap(ramp, cv2.COLORMAP_VIRIDIS)
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(round(frac * (height - 1)))
        depth = lo_m + frac * (hi_m - lo_m)
        cv2.line(bar, (22, y), (26, y), (255, 255, 255), 1)
        cv2.putText(bar, f"{depth:.3f}", (28, min(max(y + 4, 10), height - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.33,
                    (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(bar, "depth m", (2, height - 16 if height > 40 else height - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                (200, 200, 200), 1, cv2.LINE_AA)
    return bar


def path_markers(ax, path2d: np.ndarray) -> tuple:
    """Start (a large open ring, drawn on top) and end (a small filled square): a cycle starts and ends at home,
    so the two coincide and the start must stay visible around the end."""
    end, = ax.plot(path2d[-1, 0], path2d[-1, 1], "s", color="tab:red", ms=5, zorder=4, label="end")
    start, = ax.plot(path2d[0, 0], path2d[0, 1], "o", mfc="none", mec="tab:green", mew=2, ms=13, zorder=5,
                     label="start")
    return start, end


def write_cycle_pictures(run: RunLog, n: int, out: Path) -> list[Path]:
    """cycle-N-depth.png, cycle-N-color.png (tiles, scores, grasps) and cycle-N-path.png (the TCP path)."""
    import cv2

    c = run.cycle(n)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    frame = frame_of(c)
    if frame is not None:
        d = np.asarray(frame.depth, dtype=np.float32)
        valid = d > 0
        # Near (objects, rims) bright, the bin floor and everything farther dark: the range is the nearest 0.5 %
        # of the pixels to the median depth.
        lo, hi = (np.percentile(d[valid], [0.5, 50]) if valid.any() else (0.0, 1.0))
        norm = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
        depth_bgr = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        depth_bgr[~valid] = 0
        for name, img in (("depth", depth_bgr), ("color", cv2.cvtColor(np.asarray(frame.color), cv2.COLOR_RGB2BGR))):
            p = out / f"cycle-{n}-{name}.png"
            pic = _draw_overlay(img, c, frame)
            if name == "depth":  # what the colours mean: near bright, far dark, in metres from the camera
                pic = np.hstack([pic, depth_colour_bar(pic.shape[0], float(lo), float(hi))])
            cv2.imwrite(str(p), pic)
            written.append(p)
    path = tcp_path(c)
    if len(path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        cfg, _ = run_config(run)
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
        cx, cy, cz = cfg.bin.center
        sx, sy, h = cfg.bin.size_x, cfg.bin.size_y, cfg.bin.wall_height
        for ax, (i, j), lab in ((axes[0], (0, 1), ("x (m)", "y (m)")), (axes[1], (0, 2), ("x (m)", "z (m)"))):
            ax.plot(path[:, i], path[:, j], "-", color="tab:blue", lw=1.5, label="TCP")
            path_markers(ax, path[:, [i, j]])
            if j == 1:
                ax.add_patch(plt.Rectangle((cx - sx / 2, cy - sy / 2), sx, sy, fill=False, ec="k", lw=1, label="bin"))
            else:
                ax.add_patch(plt.Rectangle((cx - sx / 2, cz), sx, h, fill=False, ec="k", lw=1, label="bin"))
            g = c.summary.get("grasp")
            if g:
                ax.plot(g["contact"][i], g["contact"][j], "x", color="magenta", ms=9, label="executed contact")
            ax.set_xlabel(lab[0])
            ax.set_ylabel(lab[1])
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
        axes[0].set_title("top view")
        axes[1].set_title("side view")
        axes[1].legend(fontsize=7, loc="best")
        fig.suptitle(f"cycle {n}: robot TCP path ({len(path)} samples), {c.summary.get('kind')}")
        p = out / f"cycle-{n}-path.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    return written
