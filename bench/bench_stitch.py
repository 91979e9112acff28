"""Stitching benchmark (issue 3): speed per frame, pairwise registration error, drift, ground-point
localisation, peak RSS against run length, and OpenCV's cv2.Stitcher (SCANS) on the same frames.

    .venv/bin/python -m bench.bench_stitch --distances 10 30 --peer-m 4
    .venv/bin/python -m bench.bench_stitch --conditions --length 30 [--rows fps4 shadows ...] [--gyro] [--road-seed S] [--plain-chain | --new-chain | --chain-gate N | --cross-links N] [--set KEY=VALUE]

``--conditions`` renders each row of ``drivers.sim.conditions.table`` (frame rates, speeds with
stops, shadows, exposure steps, low texture, wet patches, a lane change, vibration x2) and prints
per row: share of frames placed by image registration, the ladder's rung counts, end drift,
largest camera position error, largest single-frame jump, error at 2 m and per-frame time.
``--baseline-tree DIR`` runs the stitcher of another checkout (e.g. ``git archive`` of an older
commit) on the same bundles, for a before/after table. ``--gyro`` renders the bundles with a
``pose.csv`` from the simulated gyro (drivers.sim.imu), which the stitcher then reads.

Each measurement runs in its own subprocess (peak RSS per measurement). Simulated bundles are
rendered once into --work (default /tmp/bench_stitch) by drivers.sim.offline.render_bundle.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def bundle_for(work: Path, distance_m: float) -> Path:
    from drivers.sim.offline import render_bundle
    from core.config import RoverConfig
    out = work / f"run_{distance_m:g}m"
    if (out / "done").exists():
        return Path((out / "done").read_text())
    cfg = RoverConfig()
    cfg.sim.road.length_m = distance_m + 5
    b = Path(render_bundle(cfg, out, distance_m, 0.5))
    (out / "done").write_text(str(b))
    return b


# ---- truth helpers -------------------------------------------------------------------
def true_bev_homography(rect, cam, pose_new, pose_prev, grid):
    """Where BEV px ``grid`` of the new frame truly lie in the previous frame's BEV (true camera poses)."""
    from vision.camera_model import camera_axes_in_vehicle, rot_z
    import cv2
    m1, m2 = cv2.convertMaps(rect._map1, rect._map2, cv2.CV_32FC1)
    c, r = grid[:, 0].astype(int), grid[:, 1].astype(int)
    q = np.stack([m1[r, c], m2[r, c]], 1).astype(np.float64)
    n = cam.undistort_points(q)
    x, y, z, h, pitch = pose_new
    R = rot_z(h) @ camera_axes_in_vehicle(pitch)
    rays = np.c_[n, np.ones(len(n))] @ R.T
    s = z / -rays[:, 2]
    ground = np.array([x, y]) + rays[:, :2] * s[:, None]
    xp, yp, zp, hp, pp = pose_prev
    uv = cam.project_ground(ground, (xp, yp, zp), hp, pp - cam.tilt_deg)
    und = cam.undistort_points(uv)
    und_px = und @ cam.K[:2, :2].T + cam.K[:2, 2]
    b = np.c_[und_px, np.ones(len(und_px))] @ rect.H_rect.T
    return b[:, :2] / b[:, 2:3]


def measure_ours(bundle: Path, localise: bool) -> dict:
    import cv2
    cv2.setNumThreads(1)
    from drivers.sim.truth import load_truth
    from core.bundle import BundleReader
    from vision.camera_model import CameraModel
    from core.config import RoverConfig
    from vision.cli import odometry_at
    from vision.register import apply_h
    from vision.stitch import Stitcher
    rd = BundleReader(bundle)
    cam, frames = CameraModel.load(rd.camera_yaml), rd.frames()
    truth = load_truth(bundle / "sim")
    tf = truth.frames
    tpose = {int(t): (x, y, z, hd, p) for t, x, y, z, hd, p in
             zip(tf["t_ns"], tf["x_m"], tf["y_m"], tf["z_m"], tf["heading_rad"], tf["pitch_deg"])}
    odo = odometry_at(rd.speed(), np.array([f.t_ns for f in frames]))
    cfg = RoverConfig().vision.stitch
    out = bundle.parent / "bench_strip"
    out.mkdir(exist_ok=True)
    times, err_h, err_rigid = [], [], []
    t_of = {}
    with Stitcher(cfg, cam, out) as st:
        gx, gy = np.meshgrid(np.linspace(10, st.rect.width - 11, 10), np.linspace(10, st.rect.height - 11, 10))
        grid = np.stack([gx.ravel(), gy.ravel()], 1).round()    # integer px: the truth looks up the remap table
        for k, rec in enumerate(frames):
            img = rd.read_image(rec)
            t0 = time.perf_counter()
            st.add(rec.index, rec.t_ns, img, float(odo[k]))
            times.append(time.perf_counter() - t0)
            t_of[rec.index] = rec.t_ns
            lr = st.last_registration
            if lr is not None and k > 0 and lr[1].ok:
                prev_idx, reg = lr
                true = true_bev_homography(st.rect, cam, tpose[rec.t_ns], tpose[t_of[prev_idx]], grid)
                err_h.append(np.median(np.linalg.norm(apply_h(reg.H, grid) - true, axis=1)))
                err_rigid.append(np.median(np.linalg.norm(apply_h(reg.rigid, grid) - true, axis=1)))
        counts = dict(st.counts)
    traj = np.loadtxt(out / "strip" / "trajectory.csv", delimiter=",", skiprows=1, ndmin=2)
    tx = np.array([tpose[int(t)][0] for t in traj[:, 1]])
    ty = np.array([tpose[int(t)][1] for t in traj[:, 1]])
    dist_true = np.array([float(np.interp(t, tf["t_ns"], tf["distance_m"])) for t in traj[:, 1]])
    pos_err = np.hypot(traj[:, 2] - tx, traj[:, 3] - ty)
    odo_frames = np.array([float(odo[k]) for k in range(len(frames))])
    drift = {}
    for d in (10.0, 30.0, 100.0):
        if dist_true[-1] >= d - 0.05:
            k = int(np.argmin(np.abs(dist_true - d)))
            drift[f"{d:g}m"] = {"ours_pct": 100 * pos_err[k] / dist_true[k],
                                "odometry_pct": 100 * abs((odo_frames[k] - odo_frames[0]) - dist_true[k]) / dist_true[k]}
    res = {"frames": len(frames), "counts": counts, "load_avg_1min": os.getloadavg()[0],
           "ms_per_frame_median": 1000 * float(np.median(times[1:])),
           "ms_per_frame_p95": 1000 * float(np.percentile(times[1:], 95)),
           "pair_err_h_px_median": float(np.median(err_h)), "pair_err_h_px_p95": float(np.percentile(err_h, 95)),
           "pair_err_rigid_px_median": float(np.median(err_rigid)),
           "pair_err_rigid_px_p95": float(np.percentile(err_rigid, 95)),
           "final_pos_err_mm": 1000 * float(pos_err[-1]), "max_pos_err_mm": 1000 * float(pos_err.max()),
           "drift": drift}
    if localise:
        res["localise_mm"] = localisation_error(out, truth, float(tx[-1]))
    return res


def localisation_error(out: Path, truth, x_end: float) -> dict:
    """Ground points read from the strip vs where the true texture has them (template search)."""
    import cv2
    from vision.strip_store import StripStore
    s = StripStore.open(out)
    errs = []
    for x in np.arange(0.6, x_end - 0.2, max(0.5, x_end / 40)):
        for y in (-0.2, 0.0, 0.2):
            u, v = s.run_to_pixel(np.array([[x, y]]))[0].round().astype(int)
            patch, valid = s.read_region(u - 40, v - 40, u + 41, v + 41)
            if not valid.all():
                continue
            tex, _ = truth.texture(x - 0.2, x + 0.2)
            tu, tv = truth.ground_to_texture_px(np.array([[x, y]]), x - 0.2)[0].round().astype(int)
            search = tex[tv - 100:tv + 101, tu - 100:tu + 101]
            r = cv2.matchTemplate(cv2.cvtColor(search, cv2.COLOR_BGR2GRAY), cv2.cvtColor(patch, cv2.COLOR_BGR2GRAY),
                                  cv2.TM_CCOEFF_NORMED)
            _, score, _, loc = cv2.minMaxLoc(r)
            if score > 0.4:
                errs.append(math.hypot(loc[0] - 60, loc[1] - 60) * truth.r_m * 1000)
    return {"points": len(errs), "median": float(np.median(errs)), "max": float(np.max(errs))}


def measure_peer(bundle: Path, distance_m: float, mode: str) -> dict:
    """cv2.Stitcher in SCANS mode on every 2nd frame of the first ``distance_m`` (raw or rectified)."""
    import cv2
    cv2.setNumThreads(1)
    from drivers.sim.truth import load_truth
    from core.bundle import BundleReader
    from vision.camera_model import CameraModel
    from core.config import RoverConfig
    from vision.rectify import Rectifier
    rd = BundleReader(bundle)
    cam, frames = CameraModel.load(rd.camera_yaml), rd.frames()
    truth = load_truth(bundle / "sim")
    tf = truth.frames
    n = int(distance_m / 0.05) + 1
    sel = frames[:n:2]
    rect = Rectifier(cam, 1.0, RoverConfig().vision.stitch.footprint_far_m) if mode == "rectified" else None
    imgs = [rd.read_image(r) for r in sel]
    if rect is not None:
        imgs = [rect.warp(im) for im in imgs]
    t0 = time.perf_counter()
    stitcher = cv2.Stitcher.create(cv2.Stitcher_SCANS)
    try:
        status, pano = stitcher.stitch(imgs)
    except cv2.error as e:
        status, pano = -1, None
        print(f"cv2.Stitcher raised: {e}", file=sys.stderr)
    dt = time.perf_counter() - t0
    res = {"mode": mode, "frames": len(imgs), "seconds": dt, "status": int(status), "success": status == 0}
    if status == 0 and rect is not None:
        d_true = float(np.interp(sel[-1].t_ns, tf["t_ns"], tf["distance_m"]) - np.interp(sel[0].t_ns, tf["t_ns"], tf["distance_m"]))
        expected_px = (d_true + rect.footprint.x_far_m - rect.footprint.x_near_m) * 1000
        res["length_err_pct"] = 100 * abs(pano.shape[1] - expected_px) / (d_true * 1000)
        res["pano_shape"] = list(pano.shape[:2])
    elif status == 0:
        res["pano_shape"] = list(pano.shape[:2])
        res["length_err_pct"] = None       # raw frames: no metric scale to compare against
    return res


def condition_bundle(work: Path, length_m: float, cond, gyro: bool = False, road_seed: int | None = None) -> Path:
    from drivers.sim.offline import render_bundle
    from core.config import RoverConfig
    seed_tag = "" if road_seed is None else f"_seed{road_seed}"
    out = work / f"cond_{length_m:g}m{'_gyro' if gyro else ''}{seed_tag}" / cond.name
    if (out / "done").exists():
        return Path((out / "done").read_text())
    import shutil
    shutil.rmtree(out, ignore_errors=True)
    cfg = RoverConfig()
    cfg.sim.road.length_m = length_m + 5
    if road_seed is not None:         # another road (held-out checks); the default road is seed 7
        cfg.sim.road.seed = road_seed
    b = Path(render_bundle(cfg, out / "bundle", length_m, conditions=cond, imu=gyro))
    (out / "done").write_text(str(b))
    return b


def apply_overrides(cfg, overrides):
    """The stitch config ``cfg`` with ``KEY=VALUE`` settings (--set), each value read as YAML and the
    whole validated by the config schema (core.configschema: unknown keys, types and ranges)."""
    from core.configschema import from_dict, safe_load_bounded, to_dict
    from core.errors import ConfigError
    data = to_dict(cfg)
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: expected KEY=VALUE")
        data[key] = safe_load_bounded(text, f"--set {key}", error=SystemExit)
    try:
        return from_dict(type(cfg), data, source="--set")
    except ConfigError as e:
        raise SystemExit(str(e)) from None


def measure_conditions(bundle: Path, out_name: str = "bench_strip", new_chain: bool = False,
                       fine_link: bool = False, gyro_fusion: bool = True, mount_gate: float | None = None,
                       cross_links: int = 0, chain_gate: float | None = None, plain: bool = False,
                       overrides: tuple[str, ...] = ()) -> dict:
    """Stitch one conditions bundle as `rover stitch` does and score it against the simulator's truth."""
    import csv
    import cv2
    cv2.setNumThreads(1)
    from drivers.sim.truth import load_truth
    from core.bundle import BundleReader
    from vision.camera_model import CameraModel
    from core.config import RoverConfig
    from vision.cli import odometry_at
    from vision.stitch import Stitcher
    rd = BundleReader(bundle)
    cam, frames = CameraModel.load(rd.camera_yaml), rd.frames()
    tf = load_truth(bundle / "sim").frames
    tpose = {int(t): (x, y) for t, x, y in zip(tf["t_ns"], tf["x_m"], tf["y_m"])}
    tdist = {int(t): d for t, d in zip(tf["t_ns"], tf["distance_m"])}
    thead = {int(t): h for t, h in zip(tf["t_ns"], tf["heading_rad"])}
    t_all = np.array([f.t_ns for f in frames])
    odo = odometry_at(rd.speed(), t_all)
    pose = rd.pose()
    heading = (np.interp(t_all, pose["t_ns"], np.unwrap(pose["heading_rad"])) if pose is not None and len(pose)
               else np.zeros(len(frames)))
    out = bundle.parent / out_name
    out.mkdir(exist_ok=True)
    times, cpu = [], []
    cfg = RoverConfig().vision.stitch
    if new_chain:                     # the opt-in chain of issue 12 (baseline trees lack the keys)
        cfg.mount_solve = cfg.fine_keyframe_link = True
    if plain:                         # the chain before session 9: no fine link, no gate
        cfg.fine_keyframe_link, cfg.chain_min_frames_per_keyframe = False, 0.0
    if fine_link:                     # the finer keyframe link alone
        cfg.fine_keyframe_link = True
    if mount_gate is not None:        # the mount solve only at this many frames per keyframe or more
        cfg.mount_solve, cfg.chain_min_frames_per_keyframe = True, mount_gate
    if cross_links:
        cfg.cross_links = cross_links
    if chain_gate is not None:        # the gate alone (it switches the fine link; the mount solve stays as set)
        cfg.chain_min_frames_per_keyframe = chain_gate
    cfg = apply_overrides(cfg, overrides)
    # a bundle with the simulated gyro's pose.csv: the stitcher fuses its rotation (vision.gyro_fusion)
    gyro_kw = {"gyro_sigma_rad": RoverConfig().pose.sim_imu_noise_rad} if pose is not None and gyro_fusion else {}
    with Stitcher(cfg, cam, out, **gyro_kw) as st:
        for k, rec in enumerate(frames):
            img = rd.read_image(rec)
            t0, c0 = time.perf_counter(), time.process_time()
            st.add(rec.index, rec.t_ns, img, float(odo[k]), float(heading[k]))
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    with (out / "strip" / "placements.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    rungs: dict[str, int] = {}
    for r in rows:
        # older stitchers have no rung column: a flagged frame with no inliers was placed by odometry
        rung = r.get("rung") or ("skipped" if r["h00"] == "" else
                                 ("odometry" if r["fallback"] == "1" and r["inliers"] == "0" else "image"))
        rungs[rung] = rungs.get(rung, 0) + 1
    by_image = sum(v for k, v in rungs.items() if k not in ("odometry", "skipped"))
    traj = np.loadtxt(out / "strip" / "trajectory.csv", delimiter=",", skiprows=1, ndmin=2)
    est = traj[:, 2:4]
    true = np.array([tpose[int(t)] for t in traj[:, 1]])
    dist = np.array([tdist[int(t)] for t in traj[:, 1]])
    err = est - true
    pos_err = np.hypot(err[:, 0], err[:, 1])
    h = np.array([thead[int(t)] for t in traj[:, 1]])
    lateral = -np.sin(h) * err[:, 0] + np.cos(h) * err[:, 1]      # across the true path
    jump = np.hypot(*np.diff(err, axis=0).T) if len(err) > 1 else np.zeros(1)
    k2 = int(np.argmin(np.abs(dist - 2.0)))
    return {"frames": len(frames), "by_image_pct": 100.0 * by_image / max(1, len(rows)), "rungs": rungs,
            "end_drift_pct": 100.0 * float(pos_err[-1]) / max(float(dist[-1]), 1e-9),
            "max_pos_err_mm": 1000.0 * float(pos_err.max()), "max_lateral_err_mm": 1000.0 * float(np.abs(lateral).max()),
            "max_jump_mm": 1000.0 * float(jump.max()),
            "err_at_2m_mm": 1000.0 * float(pos_err[k2]), "along_err_at_2m_mm": 1000.0 * float(err[k2, 0]),
            "ms_per_frame_median": 1000.0 * float(np.median(times[1:])),
            "ms_per_frame_p95": 1000.0 * float(np.percentile(times[1:], 95)), "distance_m": float(dist[-1]),
            # CPU time of the process (all its threads) per add: on a loaded machine the wall clock
            # includes the time the process waited for a core
            "cpu_ms_per_frame_median": 1000.0 * float(np.median(cpu[1:])),
            "load_avg_1min": os.getloadavg()[0]}


def run_conditions(args) -> dict:
    from drivers.sim.conditions import table
    rows = [c for c in table(args.length) if not args.rows or c.name in args.rows]
    if args.rows and len(rows) != len(args.rows):
        known = [c.name for c in table(args.length)]
        raise SystemExit(f"--rows: unknown row(s) {sorted(set(args.rows) - set(known))}; known: {known}")
    results = {}
    hdr = (f"| row | frames | by image | rungs (kf/prev/wide/dense/odo) | end drift | max pos err | "
           f"max jump | err @2 m | ms/frame | max lateral | cpu ms/frame |")
    print(hdr + "\n" + "|---" * 11 + "|", flush=True)
    for c in rows:
        b = condition_bundle(args.work, args.length, c, args.gyro, args.road_seed)
        extra = (["--baseline-tree", str(args.baseline_tree)] if args.baseline_tree else []) + \
            (["--new-chain"] if args.new_chain else []) + (["--fine-link"] if args.fine_link else []) + \
            (["--no-gyro-fusion"] if args.no_gyro_fusion else []) + \
            (["--mount-gate", str(args.mount_gate)] if args.mount_gate is not None else []) + \
            (["--cross-links", str(args.cross_links)] if args.cross_links else []) + \
            (["--chain-gate", str(args.chain_gate)] if args.chain_gate is not None else []) + \
            (["--plain-chain"] if args.plain_chain else []) + [f"--set={kv}" for kv in args.set]
        r = run_child(["--what", "conditions", "--bundle", str(b)] + extra)
        results[c.name] = r
        if "rungs" not in r:
            print(f"| {c.name} | failed: {r.get('error')} |", flush=True)
            continue
        g = r["rungs"]
        rung_s = "/".join(str(g.get(k, 0)) for k in ("keyframe", "previous", "wide", "dense", "odometry"))
        if "image" in g:
            rung_s = f"image {g['image']}, odo {g.get('odometry', 0)}"
        print(f"| {c.name} | {r['frames']} | {r['by_image_pct']:.1f} % | {rung_s} | {r['end_drift_pct']:.3f} % | "
              f"{r['max_pos_err_mm']:.1f} mm | {r['max_jump_mm']:.1f} mm | {r['err_at_2m_mm']:.1f} mm | "
              f"{r['ms_per_frame_median']:.1f} | {r.get('max_lateral_err_mm', float('nan')):.1f} mm | "
              f"{r.get('cpu_ms_per_frame_median', float('nan')):.1f} |", flush=True)
    tag = ("baseline" if args.baseline_tree else "ours") + ("_gyro" if args.gyro else "") + _variant_tag(args) + \
        ("" if args.road_seed is None else f"_seed{args.road_seed}") + (f"_{args.tag}" if args.tag else "")
    (args.work / f"conditions_{args.length:g}m_{tag}.json").write_text(json.dumps(results, indent=1))
    return results


def _variant_tag(args) -> str:
    """The chain variant's suffix, of the strip folder and the results file alike."""
    return ("_new" if args.new_chain else "") + ("_fine" if args.fine_link else "") + \
        ("_nofusion" if args.no_gyro_fusion else "") + \
        ("" if args.mount_gate is None else f"_gate{args.mount_gate:g}") + (f"_cross{args.cross_links}" if args.cross_links else "") + \
        ("" if args.chain_gate is None else f"_chaingate{args.chain_gate:g}") + ("_plain" if args.plain_chain else "") + \
        "".join("_" + kv.replace("=", "").replace("_", "") for kv in args.set)


def child(args) -> None:
    bundle = Path(args.bundle)
    if args.baseline_tree:
        # the stitcher (vision/, rover/, drivers/) of another checkout, on the same bundle
        sys.path.insert(0, str(Path(args.baseline_tree).resolve()))
    if args.what == "conditions":
        # its own output folder: a baseline run may go on beside ours on the same bundles
        name = "bench_strip_baseline" if args.baseline_tree else "bench_strip" + _variant_tag(args)
        # a baseline tree's stitcher predates the fusion
        r = measure_conditions(bundle, name, args.new_chain, args.fine_link,
                               gyro_fusion=not (args.no_gyro_fusion or args.baseline_tree), mount_gate=args.mount_gate,
                               cross_links=args.cross_links, chain_gate=args.chain_gate,
                               plain=args.plain_chain, overrides=tuple(args.set))
    elif args.what == "ours":
        r = measure_ours(bundle, args.localise)
    else:
        r = measure_peer(bundle, args.peer_m, args.what)
    # VmHWM: this process's own peak RSS (wait4's ru_maxrss would include the parent at fork time)
    hwm = next(l for l in Path("/proc/self/status").read_text().splitlines() if l.startswith("VmHWM"))
    r["peak_rss_mb"] = int(hwm.split()[1]) / 1024
    print("RESULT " + json.dumps(r))


def run_child(argv: list[str]) -> dict:
    # one core: OpenCV is held to one thread in the child, and numpy's BLAS must be too, before
    # numpy loads: an idle second BLAS thread spins after each large product (the fine link's
    # matching), and its spinning was counted as per-frame CPU time (57 ms where the frame took 30)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "bench.bench_stitch", "--child", *argv],
                            stdout=subprocess.PIPE, text=True, cwd=Path(__file__).resolve().parents[1], env=env)
    t0 = time.perf_counter()
    _, status, ru = os.wait4(proc.pid, 0)
    out = proc.stdout.read()
    line = next((l for l in out.splitlines() if l.startswith("RESULT ")), None)
    r = json.loads(line[7:]) if line else {"error": f"exit status {status}", "success": False}
    r["wall_s"] = time.perf_counter() - t0
    return r


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--distances", type=float, nargs="+", default=[10, 30])
    ap.add_argument("--peer-m", type=float, default=4.0, help="stretch given to cv2.Stitcher")
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_stitch"))
    ap.add_argument("--child", action="store_true")
    ap.add_argument("--what", default="ours")
    ap.add_argument("--bundle")
    ap.add_argument("--localise", action="store_true")
    ap.add_argument("--conditions", action="store_true", help="the capture-conditions table (issue 12)")
    ap.add_argument("--length", type=float, default=30.0, help="--conditions: metres per row")
    ap.add_argument("--rows", nargs="+", help="--conditions: only these rows")
    ap.add_argument("--baseline-tree", type=Path, help="stitch with the code of this checkout instead")
    ap.add_argument("--new-chain", action="store_true",
                    help="--conditions: stitch.mount_solve and stitch.fine_keyframe_link on")
    ap.add_argument("--fine-link", action="store_true",
                    help="--conditions: stitch.fine_keyframe_link on (the mount solve stays off)")
    ap.add_argument("--gyro", action="store_true", help="--conditions: bundles with the simulated gyro's pose.csv")
    ap.add_argument("--no-gyro-fusion", action="store_true",
                    help="--conditions --gyro: the gyro feeds the registration's prediction only (as before the fusion)")
    ap.add_argument("--road-seed", type=int, help="--conditions: render the rows on this road (default: the config's, 7)")
    ap.add_argument("--tag", default="", help="--conditions: suffix of the results file (parallel runs of a few rows)")
    ap.add_argument("--plain-chain", action="store_true",
                    help="--conditions: the chain before session 9 (stitch.fine_keyframe_link off, no gate)")
    ap.add_argument("--chain-gate", type=float, metavar="N",
                    help="--conditions: stitch.chain_min_frames_per_keyframe N alone (with --fine-link: the fine link gated)")
    ap.add_argument("--cross-links", type=int, default=0, metavar="N", help="--conditions: stitch.cross_links N")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="--conditions: set a stitch config key for this run (repeatable), e.g. keyframe_link_track_px=25")
    ap.add_argument("--mount-gate", type=float, metavar="N",
                    help="--conditions: stitch.mount_solve on, with chain_min_frames_per_keyframe N (it gates --fine-link too)")
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    args.work.mkdir(parents=True, exist_ok=True)
    if args.conditions:
        run_conditions(args)
        return
    results = {}
    for d in args.distances:
        b = bundle_for(args.work, d)
        results[f"ours_{d:g}m"] = run_child(["--what", "ours", "--bundle", str(b)] + (["--localise"] if d >= 30 else []))
        print(json.dumps({f"ours_{d:g}m": results[f"ours_{d:g}m"]}), flush=True)
    if args.peer_m <= 0:
        (args.work / "results_ours.json").write_text(json.dumps(results, indent=1))
        return
    b = bundle_for(args.work, max(args.distances))
    for mode in ("raw", "rectified"):
        results[f"cv2_{mode}"] = run_child(["--what", mode, "--bundle", str(b), "--peer-m", str(args.peer_m)])
        print(json.dumps({f"cv2_{mode}": results[f"cv2_{mode}"]}), flush=True)
    results["ours_peer_stretch"] = run_child(["--what", "ours", "--bundle", str(bundle_for(args.work, args.peer_m))])
    print(json.dumps({"ours_peer_stretch": results["ours_peer_stretch"]}), flush=True)
    (args.work / "results.json").write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
