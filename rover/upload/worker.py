"""The ingest worker process: runs ``rover-hfr`` (or the configured command) on each queued bundle.

Started by ``rover-ingest`` as a child process, or on its own with
``python -m rover.upload.worker --data DIR [--hfr-command CMD]``. The queue lives in
SQLite (:mod:`rover.upload.hfrqueue`), so jobs survive restarts of either process; a job
interrupted by a stop is terminated and queued again.
"""
from __future__ import annotations

import argparse
import shlex
import signal
import subprocess
import sys
import threading
from pathlib import Path

from rover.errors import RoverError
from rover.upload.hfrqueue import IngestDB

DEFAULT_HFR_COMMAND = "rover-hfr"


class HfrWorker:
    def __init__(self, data_dir: Path, command: str = DEFAULT_HFR_COMMAND, *,
                 poll_s: float = 0.5, job_timeout_s: float = 6 * 3600.0):
        self.data_dir = Path(data_dir)
        self.command = shlex.split(command)
        if not self.command:
            raise RoverError("the rover-hfr command is empty")
        self.poll_s = poll_s
        self.job_timeout_s = job_timeout_s
        self.logs_dir = self.data_dir / "logs"
        self.logs_dir.mkdir(parents=True, exist_ok=True)
        self.db = IngestDB(self.data_dir)
        self.stop_event = threading.Event()

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> "HfrWorker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def run(self) -> None:
        self.db.requeue_running()
        while not self.stop_event.is_set():
            bundle = self.db.claim_next()
            if bundle is None:
                self.stop_event.wait(self.poll_s)
                continue
            self.run_job(bundle)

    def run_job(self, bundle: str) -> int | None:
        """Run the command on one bundle; None when stopped half-way (the job is queued again)."""
        log_path = self.logs_dir / f"{bundle}.hfr.log"
        argv = [*self.command, str(self.data_dir / "bundles" / bundle)]
        with log_path.open("ab") as log:
            log.write(f"$ {shlex.join(argv)}\n".encode())
            log.flush()
            try:
                proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
            except OSError as e:
                log.write(f"cannot start: {e}\n".encode())
                self.db.finish(bundle, 127, str(log_path))
                return 127
            waited = 0.0
            while True:
                try:
                    rc = proc.wait(timeout=self.poll_s)
                    break
                except subprocess.TimeoutExpired:
                    waited += self.poll_s
                    if self.stop_event.is_set() or waited >= self.job_timeout_s:
                        proc.terminate()
                        try:
                            proc.wait(timeout=10)
                        except subprocess.TimeoutExpired:
                            proc.kill()
                            proc.wait()
                        if self.stop_event.is_set():
                            self.db.requeue_running()
                            return None
                        log.write(f"timed out after {self.job_timeout_s:.0f} s\n".encode())
                        rc = 124
                        break
        self.db.finish(bundle, rc, str(log_path))
        return rc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rover-ingest-worker", description="Run rover-hfr on each received bundle")
    ap.add_argument("--data", required=True, type=Path, help="the ingest data folder")
    ap.add_argument("--hfr-command", default=DEFAULT_HFR_COMMAND, help="command run with the bundle path appended")
    ap.add_argument("--poll-s", type=float, default=0.5, help="queue poll period")
    args = ap.parse_args(argv)
    try:
        with HfrWorker(args.data, args.hfr_command, poll_s=args.poll_s) as worker:
            signal.signal(signal.SIGTERM, lambda *_: worker.stop_event.set())
            signal.signal(signal.SIGINT, lambda *_: worker.stop_event.set())
            worker.run()
    except RoverError as e:
        print(f"rover-ingest worker: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
