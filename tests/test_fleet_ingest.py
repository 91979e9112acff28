"""rover-ingest with engine: ray on a two-node Ray cluster started on this machine with
`ray start --head` and `ray start --address ...`: queued bundles refined several at a time
across both nodes with the same files as engine: local, a bundle that fails on the cluster
marked failed with its error while the others go on, and a server killed with bundles running
restarted without losing one."""
import json
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import pytest

from rover.upload.hfrqueue import IngestDB
from rover.upload.worker import HfrWorker
from tools import hfr as H
from vision.backend.pipeline import HfrOptions, run_hfr

from hfr_synth import make_bundle
from test_upload_harness import IngestProcess, write_tokens

ray = pytest.importorskip("ray")
from vision.backend.cluster import LocalCluster  # noqa: E402
from vision.backend.ray_engine import RayEngine  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
OPTS = HfrOptions(progress=False)

# rover-hfr, except that a bundle named *fail* gets a detector that raises inside the Ray worker
FAILING_HFR = r'''
import sys
from pathlib import Path
from tools import hfr as H
from vision.backend.ray_engine import RayEngine
if "fail" not in Path(sys.argv[-1]).name:
    sys.exit(H.main(sys.argv[1:]))
def detector(name):
    def detect(bgr):
        raise ValueError("this tile cannot be read")
    return detect
with RayEngine(sys.argv[sys.argv.index("--address") + 1]) as eng:
    try:
        H.run_hfr(Path(sys.argv[-1]), H.HfrOptions(progress=False), say=print, detector=detector, engine=eng)
    except Exception as e:
        print(f"rover-hfr: error: {e}")
        sys.exit(1)
'''


def snapshot(b: Path) -> dict:
    out = b / "hfr"
    met = json.loads((out / "metrics.json").read_text())
    met.pop("seconds")
    return {"geo": (out / "cracks.geojson").read_bytes(), "metrics": met,
            "tiles": {p.name: p.read_bytes() for p in sorted((out / "tiles").glob("*.png"))}}


@pytest.fixture(scope="module")
def cluster():
    """Two nodes of one CPU each, as two hosts would be; this process is a driver on it."""
    with LocalCluster(cpus_per_node=1, nodes=2) as c:
        ray.init(address=c.address, log_to_driver=False)
        try:
            c.wait_for_cpus()
            yield c
        finally:
            ray.shutdown()


def queue_bundles(data: Path, names: list[str], length_px: int = 600) -> dict[str, dict]:
    """Bundles received and queued as rover-ingest leaves them; their engine: local results."""
    want = {}
    (data / "bundles").mkdir(parents=True)
    with IngestDB(data) as db:
        for i, name in enumerate(names):
            # the failing one has no detections: its seeds come from the (raising) detector on the workers
            b, _ = make_bundle(data / "bundles" / name, length_px=length_px + 100 * i, seed=i,
                               detections="fail" not in name)
            if "fail" not in name:
                assert H.main([str(b), "--quiet"]) == 0       # the command the worker runs, engine local
                want[name] = snapshot(b)
                shutil.rmtree(b / "hfr")
            db.record_received(name, "rover01", 1, 1, "0" * 64)
    return want


def wait_jobs(data: Path, n: int, states=("done", "failed"), timeout_s: float = 300.0) -> dict[str, dict]:
    t_end = time.monotonic() + timeout_s
    with IngestDB(data) as db:
        while True:
            jobs = {r["bundle"]: db.job(r["bundle"]) for r in db.status()}
            if sum(j["state"] in states for j in jobs.values()) >= n:
                return jobs
            if time.monotonic() > t_end:
                raise AssertionError(f"jobs not {states} in time: {jobs}")
            time.sleep(0.2)


def test_bundles_run_across_two_nodes_with_the_same_files(cluster, tmp_path):
    b, _ = make_bundle(tmp_path / "run", length_px=1000)
    run_hfr(b, OPTS, say=lambda m: None)
    want = snapshot(b)
    with RayEngine(cluster.address, workers=2) as eng:
        assert len(set(eng.worker_nodes())) == 2          # one tile worker on each node
        run_hfr(b, OPTS, say=lambda m: None, engine=eng)
    assert snapshot(b) == want


def test_queued_bundles_go_to_the_cluster_and_a_failing_one_does_not_stop_the_others(cluster, tmp_path):
    data = tmp_path / "data"
    names = ["20261214T060000Z_r1", "20261214T061000Z_r1_fail", "20261214T062000Z_r1"]
    want = queue_bundles(data, names)
    script = tmp_path / "hfr_or_fail.py"
    script.write_text(FAILING_HFR)
    env_cmd = f"{sys.executable} {script} --quiet"
    stop = threading.Event()

    def work():           # the worker's database connection belongs to its thread
        with HfrWorker(data, env_cmd, poll_s=0.2, concurrency=2,
                       engine_args=["--engine", "ray", "--address", cluster.address]) as worker:
            worker.stop_event = stop
            worker.run()
    t = threading.Thread(target=work)
    t.start()
    try:
        jobs = wait_jobs(data, len(names))
    finally:
        stop.set()
        t.join(60)
    for name in names:
        log = (data / "logs" / f"{name}.hfr.log").read_text()
        if "fail" in name:
            assert jobs[name]["state"] == "failed" and jobs[name]["rc"] == 1
            assert "failed on the cluster" in log and "this tile cannot be read" in log
            assert not (data / "bundles" / name / "hfr").exists()
        else:
            assert jobs[name]["state"] == "done", log
            assert snapshot(data / "bundles" / name) == want[name]


def test_a_server_killed_with_bundles_running_loses_none_of_them(cluster, tmp_path):
    data = tmp_path / "data"
    names = [f"20261214T06{i}000Z_r2" for i in range(4)]
    want = queue_bundles(data, names)
    tokens = write_tokens(tmp_path / "tokens.txt")
    argv = ["--hfr-command", f"{sys.executable} -m tools.hfr --quiet", "--engine", "ray",
            "--ray-address", cluster.address, "--concurrency", "2"]
    srv = IngestProcess(data, tokens, None, *argv).start()
    try:
        [worker_pid] = [int(x) for x in open(f"/proc/{srv.proc.pid}/task/{srv.proc.pid}/children").read().split()]
        wait_jobs(data, 1, states=("running",))
        srv.kill()                                     # SIGKILL: the server stops without a word
        t_end = time.monotonic() + 60
        while os.path.exists(f"/proc/{worker_pid}") and time.monotonic() < t_end:
            time.sleep(0.1)                            # its worker notices and hands its jobs back
    finally:
        srv.stop()
    with IngestProcess(data, tokens, None, *argv):
        jobs = wait_jobs(data, len(names))
    assert {n: j["state"] for n, j in jobs.items()} == {n: "done" for n in names}
    assert max(j["attempts"] for j in jobs.values()) >= 2          # the interrupted ones ran again
    for name in names:
        assert snapshot(data / "bundles" / name) == want[name]


def test_the_worker_without_an_address_runs_its_own_cluster_and_stops_it(tmp_path):
    """rover-ingest --engine ray --ray-workers 1: the worker starts `ray start --head`, refines, stops it."""
    import signal
    import subprocess
    data = tmp_path / "data"
    want = queue_bundles(data, ["20261214T070000Z_r3"])
    proc = subprocess.Popen([sys.executable, "-m", "rover.upload.worker", "--data", str(data), "--poll-s", "0.2",
                             "--hfr-command", f"{sys.executable} -m tools.hfr --quiet",
                             "--engine", "ray", "--ray-workers", "1"], cwd=ROOT)
    try:
        jobs = wait_jobs(data, 1)
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(60)
    assert rc == 0 and jobs["20261214T070000Z_r3"]["state"] == "done"
    log = (data / "logs" / "20261214T070000Z_r3.hfr.log").read_text()
    assert "--engine ray --address 127.0.0.1:" in log          # its rover-hfr used the worker's cluster
    assert snapshot(data / "bundles" / "20261214T070000Z_r3") == want["20261214T070000Z_r3"]
