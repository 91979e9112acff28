"""engine: ray against engine: local: the same files from the same bundle, whatever the worker
count, a worker killed mid-tile, the model shipped to the workers; bad addresses refused."""
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.errors import BundleError, ClusterError
from tools import hfr as H
from vision.backend.pipeline import HfrOptions, run_hfr
from vision.backend.lock import BundleLock

from hfr_synth import make_bundle

ray = pytest.importorskip("ray")
from vision.backend.ray_engine import RayEngine, SeedSpec, TileWorker  # noqa: E402
from vision.backend.seeding import default_model, model_blob  # noqa: E402

OPTS = HfrOptions(progress=False)
ROOT = Path(__file__).resolve().parent.parent


def snapshot(b: Path) -> dict:
    """What must be identical between engines: geojson, metrics (less its wall time), mask tiles."""
    out = b / "hfr"
    met = json.loads((out / "metrics.json").read_text())
    met.pop("seconds")
    tiles = {p.name: p.read_bytes() for p in sorted((out / "tiles").glob("*.png"))}
    return {"geo": (out / "cracks.geojson").read_bytes(), "metrics": met, "tiles": tiles}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def dark_detector(name):
    return lambda bgr: (cv2.GaussianBlur(bgr[..., 0], (0, 0), 3) < 135).astype(np.uint8) * 255


class KillOnce:
    """A detector factory whose worker process SIGKILLs itself in its second tile, once per test
    (the marker file says it happened): a worker dying mid-tile, as a crash or an OOM kill would."""

    def __init__(self, marker: str | None):
        self.marker = marker

    def __call__(self, name):
        calls = [0]
        marker = self.marker

        def detect(bgr):
            calls[0] += 1
            if marker is not None and calls[0] == 2:
                try:
                    os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                except FileExistsError:
                    pass
                else:
                    os.kill(os.getpid(), signal.SIGKILL)
            return dark_detector(name)(bgr)
        return detect


# ---- before any Ray is started in this process -------------------------------------------------
def test_an_address_that_does_not_answer_is_refused_and_nothing_is_written(tmp_path, capsys, monkeypatch):
    b, _ = make_bundle(tmp_path / "run", length_px=300)
    addr = f"127.0.0.1:{free_port()}"
    with pytest.raises(ClusterError, match=addr):
        RayEngine(addr)
    monkeypatch.setenv("RAY_ADDRESS", addr)            # auto follows it, and is checked the same way
    with pytest.raises(ClusterError, match=addr):
        RayEngine("auto")
    monkeypatch.delenv("RAY_ADDRESS")
    assert H.main([str(b), "--quiet", "--engine", "ray", "--address", addr]) == 1
    assert "nothing answers" in capsys.readouterr().err
    assert not (b / "hfr").exists() and not (b / ".hfr.tmp").exists()
    assert H.main([str(b), "--quiet", "--engine", "ray", "--address", "nonsense"]) == 1
    assert "HOST:PORT" in capsys.readouterr().err
    assert H.main([str(b), "--quiet", "--workers", "2"]) == 1          # --workers means engine ray
    assert not (b / "hfr").exists()


# ---- one small local cluster for the rest of the module ---------------------------------------
@pytest.fixture(scope="module")
def cluster():
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False, namespace="rover-hfr-test")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def sim_bundle(tmp_path_factory):
    """A real (simulated, rendered) bundle: frames, odometry, no detections, stitched as the rover's would be."""
    from drivers.sim.offline import render_bundle
    from core.config import load_config
    from vision.cli import stitch_bundle
    cfg = load_config(None, {"sim": {"road": {"length_m": 3.0}}, "camera": {"fps": 5.0}})
    b = render_bundle(cfg, tmp_path_factory.mktemp("sim") / "20261214T060000Z_sim01", 1.2)
    stitch_bundle(b, progress=False)
    return b


@pytest.mark.parametrize("variant", ["yolo+hfr", "hfr-only"])
def test_real_bundle_same_files_from_both_engines_and_any_worker_count(cluster, sim_bundle, variant):
    """yolo+hfr detects afresh with the shipped ONNX model in the workers; hfr-only seeds classically."""
    opts = HfrOptions(variant=variant, progress=False)
    local = run_hfr(sim_bundle, opts, say=lambda m: None)
    want = snapshot(sim_bundle)
    assert local.tiles > 2 and want["tiles"]
    for workers in ((1, 2) if variant == "hfr-only" else (2,)):     # the detector's ONNX runs are the slow part
        with RayEngine(workers=workers) as eng:
            res = run_hfr(sim_bundle, opts, say=lambda m: None, engine=eng)
        assert res.tiles == local.tiles
        assert snapshot(sim_bundle) == want, f"{variant}, {workers} worker(s)"


def test_bundle_detections_are_sent_with_their_windows(cluster, tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=900)
    local = run_hfr(b, OPTS, say=lambda m: None)
    want = snapshot(b)
    with RayEngine(workers=2) as eng:
        res = run_hfr(b, OPTS, say=lambda m: None, engine=eng)
    assert len(res.cracks) == len(local.cracks) == 1 and res.notes == local.notes
    assert snapshot(b) == want


def test_a_worker_killed_mid_tile_is_retried_and_the_result_is_the_same(cluster, tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=1100, detections=False)
    run_hfr(b, OPTS, say=lambda m: None, detector=KillOnce(None))
    want = snapshot(b)
    marker = tmp_path / "killed"
    with RayEngine(workers=2) as eng:
        before = eng.worker_pids()
        run_hfr(b, OPTS, say=lambda m: None, detector=KillOnce(str(marker)), engine=eng)
        after = eng.worker_pids()
    assert marker.exists()                                  # a worker did die in a tile
    assert len(set(before) - set(after)) == 1               # ... and Ray started another in its place
    assert snapshot(b) == want


def test_the_model_travels_to_the_workers_as_bytes(cluster, tmp_path):
    """The worker builds its detector from the driver's bytes: the file is gone before it loads."""
    src = default_model()
    path = tmp_path / "fleet-test-model.onnx"
    path.write_bytes(src.read_bytes())
    side = src.with_name(src.stem + ".decode.json")
    if side.exists():
        (tmp_path / "fleet-test-model.decode.json").write_bytes(side.read_bytes())
    from vision.hfr.refine import load_hfr_config
    spec = SeedSpec("yolo", load_hfr_config(), None, path.name, model_blob(path))
    for p in tmp_path.glob("fleet-test-model*"):
        p.unlink()
    worker = ray.remote(TileWorker).options(num_cpus=1).remote()
    try:
        desc, notes = ray.get(worker.open_source.remote("k", [ray.put(spec)]))
    finally:
        ray.kill(worker)
    assert desc == "yolo (fleet-test-model.onnx) run afresh by rover-hfr" and notes == []


def test_a_bundle_is_never_refined_twice_at_once(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=300)
    run_hfr(b, OPTS, say=lambda m: None)
    before = snapshot(b)
    (b / ".hfr.tmp").mkdir()
    (b / ".hfr.tmp" / "half-built").write_text("another run's work")
    with BundleLock(b):
        with pytest.raises(BundleError, match="already being refined"):
            run_hfr(b, OPTS, say=lambda m: None)
        # the other run's folder and the last result are untouched
        assert (b / ".hfr.tmp" / "half-built").exists() and snapshot(b) == before
    run_hfr(b, OPTS, say=lambda m: None)                  # free again once it ends
    assert not (b / ".hfr.tmp").exists()


def test_cli_engine_ray_starts_and_stops_its_own_local_ray(tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=600)
    run_hfr(b, OPTS, say=lambda m: None)
    want = snapshot(b)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "tools.hfr", str(b), "--quiet", "--engine", "ray", "--workers", "2"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "1 crack(s)" in p.stdout
    assert snapshot(b) == want
