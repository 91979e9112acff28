"""`rover stitch`, `rover mosaic` and `rover calibrate` (registered into rover/cli.py)."""
from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

import numpy as np

from core.errors import BundleError, RoverError, VisionError
from vision.camera_model import CameraModel


def odometry_at(speed: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """Odometry distance interpolated at ``t_ns`` (speed.csv need not share the frame clock ticks)."""
    if len(speed) == 0:
        raise BundleError("speed.csv: no odometry rows")
    order = np.argsort(speed["t_ns"], kind="stable")
    t, d = speed["t_ns"][order].astype(np.float64), speed["distance_m"][order]
    return np.interp(np.asarray(t_ns, dtype=np.float64), t, d)


SPEED_LOG_GRACE_NS = 250_000_000     # a log ending this little before a frame is not worth a flag


def odometry_flags(speed: np.ndarray, t_ns: np.ndarray, odo: np.ndarray, path: Path) -> list[str]:
    """Frames after the speed log ends: odometry extrapolated at the last speed (in place in ``odo``,
    which holds the clamped interpolation), and for those well past the end a remark naming the
    file (it goes into placements.csv)."""
    flags = [""] * len(t_ns)
    if len(speed) == 0:
        return flags
    last = int(np.argmax(speed["t_ns"]))
    t_end = int(speed["t_ns"][last])
    v = float(speed["speed_mps"][last])
    for k, t in enumerate(np.asarray(t_ns, dtype=np.int64)):
        if t > t_end:
            odo[k] = float(speed["distance_m"][last]) + v * (t - t_end) * 1e-9
            if t > t_end + SPEED_LOG_GRACE_NS:
                flags[k] = (f"{path}: ends {(t - t_end) / 1e9:.2f} s before this frame (last t_ns {t_end}); "
                            f"odometry extrapolated at {v:.3f} m/s")
    return flags


def stitch_bundle(bundle: str | Path, cfg=None, progress: bool = False, debug=None) -> dict:
    """(Re)build ``<bundle>/strip/`` from the bundle's frames; returns the stitcher counts.

    The new strip is built beside the old one (``.strip.new``) and swapped in only when
    complete, so a failure never loses a strip already there.
    """
    from core.bundle import BundleReader
    from core.config import load_config
    from vision.stitch import Stitcher

    root = Path(bundle)
    rd = BundleReader(root)
    camera = CameraModel.load(rd.camera_yaml)
    frames = rd.frames()
    if not frames:
        raise BundleError(f"{root / 'frames.csv'}: no frames")
    if cfg is None:
        cfg_path = root / "config.yaml"
        cfg = load_config(cfg_path if cfg_path.is_file() else None)
    speed = rd.speed()
    odo = odometry_at(speed, np.array([f.t_ns for f in frames]))
    odo_flags = odometry_flags(speed, np.array([f.t_ns for f in frames]), odo, root / "speed.csv")
    pose = rd.pose()
    # unwrapped before interpolating: an IMU heading near +-pi must not swing through zero
    heading = (np.interp([f.t_ns for f in frames], pose["t_ns"], np.unwrap(pose["heading_rad"]))
               if pose is not None and len(pose) else np.zeros(len(frames)))
    tmp_name = ".strip.new"
    shutil.rmtree(root / tmp_name, ignore_errors=True)
    first_checked = False
    it = frames
    if progress:
        from tqdm import tqdm
        it = tqdm(frames, desc="stitch", unit="frame", file=sys.stderr)
    with Stitcher(cfg.vision.stitch, camera, root, debug=debug, strip_dirname=tmp_name) as st:
        for k, rec in enumerate(it):
            try:
                img = rd.read_image(rec)
            except BundleError as e:
                st.add(rec.index, rec.t_ns, None, float(odo[k]), float(heading[k]), problem=str(e), flag=odo_flags[k])
                continue
            if not first_checked:
                if img.shape[:2] != (camera.height, camera.width):
                    raise BundleError(f"{root / 'camera.yaml'}: says {camera.width}x{camera.height} but "
                                      f"{rd.frame_path(rec)} is {img.shape[1]}x{img.shape[0]}")
                first_checked = True
            st.add(rec.index, rec.t_ns, img, float(odo[k]), float(heading[k]), flag=odo_flags[k])
            if progress:
                it.set_postfix_str(f"{float(odo[k]):.1f} m, {st.counts.get('placed', 0)} placed, "
                                   f"{st.counts.get('fallback', 0)} flagged", refresh=False)
        counts = dict(st.counts)
    old = root / "strip"
    if old.exists():
        shutil.rmtree(root / ".strip.old", ignore_errors=True)
        old.rename(root / ".strip.old")
    (root / tmp_name).rename(old)
    shutil.rmtree(root / ".strip.old", ignore_errors=True)
    _refresh_manifest_strip(root)
    return counts


def _refresh_manifest_strip(root: Path) -> None:
    """A closed bundle's manifest lists strip/ files: replace those entries, touch nothing else.

    Other entries are not re-hashed, so a damaged frame still shows in `rover bundle check`.
    """
    import json
    from core.bundle import MANIFEST, content_files, sha256_file
    from core.fileio import write_atomic
    p = root / MANIFEST
    if not p.is_file():
        return
    try:
        man = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise BundleError(f"{p}: unreadable manifest, strip rebuilt but not listed: {e}") from e
    files = {k: v for k, v in man.get("files", {}).items() if not k.startswith("strip/")}
    for f in content_files(root):
        rel = str(f.relative_to(root))
        if rel.startswith("strip/"):
            files[rel] = {"sha256": sha256_file(f), "bytes": f.stat().st_size}
    man["files"] = dict(sorted(files.items()))
    write_atomic(p, json.dumps(man, indent=1))


def export_mosaic(bundle: str | Path, out: str | Path, scale: float = 1.0) -> tuple[int, int]:
    """One image of the whole strip, tile by tile (memory ~ the output image)."""
    import cv2
    from vision.strip_store import StripStore
    if not (0 < scale <= 4):
        raise VisionError(f"--scale {scale}: must be in (0, 4]")
    store = StripStore.open(bundle)
    u0, v0, u1, v1 = store.extent
    if u1 <= u0:
        raise BundleError(f"{Path(bundle) / 'strip'}: strip is empty")
    W, H = max(1, int(math.ceil((u1 - u0) * scale))), max(1, int(math.ceil((v1 - v0) * scale)))
    canvas = np.zeros((H, W, 3), np.uint8)
    T = store.tile_px
    for tu, tv in store.tile_keys:
        bgr, valid = store.read_region(tu * T, tv * T, (tu + 1) * T, (tv + 1) * T)
        bgr[~valid] = 0
        x0, y0 = int(round((tu * T - u0) * scale)), int(round((tv * T - v0) * scale))
        x1, y1 = int(round(((tu + 1) * T - u0) * scale)), int(round(((tv + 1) * T - v0) * scale))
        if x1 <= x0 or y1 <= y0:
            continue
        small = cv2.resize(bgr, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if cx1 > cx0 and cy1 > cy0:
            canvas[cy0:cy1, cx0:cx1] = small[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0]
    out = Path(out)
    if not cv2.imwrite(str(out), canvas):
        raise VisionError(f"{out}: cannot write image (extension?)")
    return W, H


def _cmd_stitch(args: argparse.Namespace) -> int:
    import time
    t0 = time.perf_counter()
    counts = stitch_bundle(args.bundle, progress=not args.quiet)
    print(f"strip written to {Path(args.bundle) / 'strip'}: {counts['placed']} frames placed, "
          f"{counts['fallback']} flagged seams, {counts['skipped']} skipped")
    print(stitch_summary(Path(args.bundle), counts, time.perf_counter() - t0))
    return 0


def stitch_summary(bundle: Path, counts: dict, seconds: float) -> str:
    """One paragraph on a stitched strip: frames used, its length and width on the ground, seams to check."""
    from vision.strip_store import StripStore
    total = counts.get("placed", 0) + counts.get("skipped", 0)
    text = f"{bundle.name}: {counts.get('placed', 0)} of {total} frames placed in {seconds:.1f} s"
    try:
        store = StripStore.open(bundle)
        u0, v0, u1, v1 = store.extent
        xy = store.pixel_to_run(np.array([[u0, v0], [u1, v1]], np.float64))
        text += (f"; the strip covers {abs(xy[1, 0] - xy[0, 0]):.2f} m of chainage, {abs(xy[1, 1] - xy[0, 1]):.2f} m across, "
                 f"at {store.mm_per_px:g} mm/px")
    except RoverError as e:
        text += f"; the strip cannot be read back ({e})"
    fb = counts.get("fallback", 0)
    text += (f"; {fb} seam(s) placed by odometry alone, flagged in strip/placements.csv: check them on the mosaic."
             if fb else "; every frame registered on the image (no flagged seams).")
    return text


def _cmd_mosaic(args: argparse.Namespace) -> int:
    w, h = export_mosaic(args.bundle, args.out, args.scale)
    print(f"{args.out}: {w}x{h}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from vision.calibrate import calibrate_command
    return calibrate_command(args)


def register(subparsers) -> None:
    p = subparsers.add_parser("stitch", help="(re)build the strip map of a bundle")
    p.add_argument("bundle", type=Path)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_stitch)
    p = subparsers.add_parser("mosaic", help="export a bundle's strip as one image")
    p.add_argument("bundle", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--scale", type=float, default=1.0, help="output pixels per strip pixel")
    p.set_defaults(func=_cmd_mosaic)
    p = subparsers.add_parser("calibrate", help="camera intrinsics (rational model) + tilt/height -> camera.yaml")
    p.add_argument("--images", type=Path, required=True, help="folder of chessboard photos")
    p.add_argument("--board", default="9x6", help="inner corners, COLSxROWS")
    p.add_argument("--square-mm", type=float, default=25.0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--ground", type=Path, help="photo of a chessboard lying flat on the ground (tilt, height)")
    p.add_argument("--ground-square-mm", type=float, help="square size of the ground board (default --square-mm)")
    p.add_argument("--tilt-deg", type=float, help="mount tilt given by hand")
    p.add_argument("--height-m", type=float, help="mount height given by hand")
    p.set_defaults(func=_cmd_calibrate)
