"""``rede inspect OUT``: one contact-sheet PNG per scene of a BOP split.

Each row is one frame: the RGB image with every object's visible-mask outline and its object id,
the depth as a colour map (black = missing), and a bar per object showing its visib_fract.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from rede.core import bop


def _colour(obj_id: int) -> tuple[int, int, int]:
    """A stable, saturated RGB colour per object id."""
    hue = (obj_id * 47) % 180
    bgr = cv2.cvtColor(np.uint8([[[hue, 230, 255]]]), cv2.COLOR_HSV2BGR)[0, 0]
    return int(bgr[2]), int(bgr[1]), int(bgr[0])


def depth_colormap(depth: np.ndarray, d_min: float | None = None, d_max: float | None = None) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) uint8 RGB (turbo), missing depth black."""
    valid = depth > 0
    if not valid.any():
        return np.zeros(depth.shape + (3,), np.uint8)
    lo = float(np.percentile(depth[valid], 1)) if d_min is None else d_min
    hi = float(np.percentile(depth[valid], 99)) if d_max is None else d_max
    norm = np.clip((depth - lo) / max(hi - lo, 1e-6), 0, 1)
    img = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[:, :, ::-1].copy()
    img[~valid] = 0
    return img


def frame_panel(rgb, depth, masks, obj_ids, visib_fract, panel_w: int = 220) -> np.ndarray:
    """One contact-sheet row: (H, 2W + panel_w, 3) uint8 RGB."""
    H, W = rgb.shape[:2]
    over = rgb.copy()
    for m, oid in zip(masks, obj_ids):
        if not m.any():
            continue
        col = _colour(oid)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(over, contours, -1, col, 2)
        ys, xs = np.nonzero(m)
        org = (int(xs.mean()) - 8, int(ys.mean()) + 5)
        cv2.putText(over, str(oid), org, cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(over, str(oid), org, cv2.FONT_HERSHEY_SIMPLEX, 0.6, col, 1, cv2.LINE_AA)
    panel = np.full((H, panel_w, 3), 255, np.uint8)
    cv2.putText(panel, "visib_fract", (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    row_h = max(12, min(24, (H - 30) // max(len(obj_ids), 1)))
    for k, (oid, vf) in enumerate(zip(obj_ids, visib_fract)):
        y = 30 + k * row_h
        cv2.putText(panel, f"{oid:>3}", (4, y + row_h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
        x1 = 36 + int((panel_w - 80) * float(np.clip(vf, 0, 1)))
        cv2.rectangle(panel, (36, y + 2), (x1, y + row_h - 4), _colour(oid), -1)
        cv2.putText(panel, f"{vf:.2f}", (panel_w - 40, y + row_h - 6), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1)
    return np.concatenate([over, depth_colormap(depth), panel], axis=1)


def contact_sheet(root: Path, split: str, scene_id: int, max_views: int = 8,
                  max_width: int = 1600) -> np.ndarray:
    """(rows * H', W', 3) uint8 RGB contact sheet of one scene."""
    scene = bop.load_scene(root, split, scene_id)
    rows = []
    for im_id in sorted(scene["gt"])[:max_views]:
        cam, gts = scene["camera"][im_id], scene["gt"][im_id]
        rgb = bop.load_rgb(bop.image_path(scene["dir"], "rgb", im_id))
        depth = bop.load_depth(bop.image_path(scene["dir"], "depth", im_id), cam["depth_scale"])
        masks = [bop.load_mask(bop.image_path(scene["dir"], "mask_visib", im_id, g))
                 for g in range(len(gts))]
        row = frame_panel(rgb, depth, masks, [g.obj_id for g in gts], [g.visib_fract for g in gts])
        cv2.putText(row, f"scene {scene_id} frame {im_id}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX,
                    0.6, (255, 255, 255), 2, cv2.LINE_AA)
        rows.append(row)
    if not rows:
        raise bop.BOPFormatError(f"scene {scene['dir']} has no frames")
    sheet = np.concatenate(rows, axis=0)
    if sheet.shape[1] > max_width:
        s = max_width / sheet.shape[1]
        sheet = cv2.resize(sheet, (max_width, int(sheet.shape[0] * s)), interpolation=cv2.INTER_AREA)
    return sheet


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", type=Path, help="BOP data set folder (holds camera.json and SPLIT/)")
    p.add_argument("--split", default="train", help="split to inspect (default: train)")
    p.add_argument("--out", type=Path, help="folder for the PNGs (default: ROOT/inspect/SPLIT)")
    p.add_argument("--scenes", type=int, nargs="*", help="scene ids (default: all)")
    p.add_argument("--max-views", type=int, default=8, help="frames per sheet (default: 8)")


def run(args) -> int:
    from rede.core.logs import progress_bar

    out = args.out or args.root / "inspect" / args.split
    out.mkdir(parents=True, exist_ok=True)
    scene_ids = args.scenes or bop.list_scenes(args.root, args.split)
    if not scene_ids:
        raise bop.BOPFormatError(f"no complete scenes in {args.root / args.split}")
    for sid in progress_bar(scene_ids, desc="inspect", unit="scene"):
        sheet = contact_sheet(args.root, args.split, sid, args.max_views)
        ok, buf = cv2.imencode(".png", sheet[:, :, ::-1])
        bop.atomic_write_bytes(out / f"scene_{sid:06d}.png", buf.tobytes())
    print(f"wrote {len(scene_ids)} contact sheets to {out}")
    return 0
