"""One run's bundle on disk: the crash-safe BundleWriter (format in docs/bundle.md).

Crash safety without fsync per frame:
- each frame is written to ``frames/.NNNNNN.jpg.tmp`` and renamed, so a reader
  never sees a partial image; its frames.csv line is appended only after the rename,
  so frames.csv never names a missing file;
- every log line goes out in one ``os.write`` on an O_APPEND descriptor: after
  ``kill -9`` the kernel still holds it, so at worst the frame being encoded is lost;
- every ``sync_interval_s`` the logs and the frames folder are fsync'ed, which bounds
  the loss on power failure to about that long; on a thread of its own, so a slow card's
  fsync never stalls capture, the watchdog or the motor heartbeat behind it;
- every frame is hashed from its encoded bytes as it is written, so manifest.json,
  written last at close, reads back only the few logs, never the frames;
  ``rover bundle repair`` (or rover-upload) writes it for a bundle whose writer died;
- the folder is flock'ed while the writer lives (rover.bundle_lock): an unlocked bundle
  without a manifest was abandoned.
Thread-safe: the vision worker logs events from its own thread.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import threading
import time
import weakref
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import yaml

from drivers.base import Frame, Odometry, Pose
from core.bundle import write_manifest
from rover.bundle_lock import BundleLock
from core.errors import BundleError, DiskFullError
from core.fileio import write_atomic
from core.clock import utc_iso, utc_now

log = logging.getLogger(__name__)

FRAMES_HEADER = "index,t_ns,file,seq,exposure_us,analogue_gain\n"
SPEED_HEADER = "t_ns,speed_mps,distance_m\n"
POSE_HEADER = "t_ns,x_m,y_m,heading_rad,cam_tilt_deg\n"


class _AppendLog:
    """An append-only text log; each line is one write(2), so kill -9 never tears it."""

    def __init__(self, path: Path, header: str | None):
        self.path = path
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self.bytes = 0
        if header and os.fstat(self.fd).st_size == 0:
            self.write(header)

    def write(self, line: str) -> None:
        data = line.encode()
        n = os.write(self.fd, data)
        if n != len(data):     # only on a full disk: the short tail is a torn line
            raise DiskFullError(f"{self.path}: no space left on device (short write, {n} of {len(data)} bytes)")
        self.bytes += n

    def sync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        if self.fd >= 0:
            os.fsync(self.fd)
            os.close(self.fd)
            self.fd = -1


def _call_ticking(fn: Callable[..., Any], args: tuple, tick: Callable[[], None] | None) -> Any:
    """``fn(*args)``; with ``tick``, on a helper thread while this one calls tick()."""
    if tick is None:
        return fn(*args)
    out: dict[str, Any] = {}

    def work() -> None:
        try:
            out["value"] = fn(*args)
        except BaseException as e:          # re-raised in the caller's thread
            out["error"] = e

    t = threading.Thread(target=work, name="bundle-manifest", daemon=True)
    t.start()
    while True:
        t.join(0.2)
        if not t.is_alive():
            break
        tick()
    if "error" in out:
        raise out["error"]
    return out["value"]


class _PeriodicSync:
    """``sync()`` every ``interval_s`` on its own thread until close(). Its first OSError ends it
    and is kept for the writer to raise on its next write (a card that fails fsync is failing)."""

    def __init__(self, sync: Callable[[], None], interval_s: float):
        # a weak reference: a writer dropped without close() is collected, and this thread ends
        self._sync, self._interval_s = weakref.WeakMethod(sync), float(interval_s)
        self._stop = threading.Event()
        self.error: OSError | None = None
        self.syncs = 0
        self._thread = threading.Thread(target=self._run, name="bundle-sync", daemon=True)
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def _run(self) -> None:
        while not self._stop.wait(self._interval_s):
            sync = self._sync()
            if sync is None:
                return
            try:
                sync()
            except OSError as e:
                self.error = e
                return
            finally:
                del sync
            self.syncs += 1

    def close(self) -> None:
        """Stops the thread; returns after a sync in progress has finished."""
        self._stop.set()
        self._thread.join()


class BundleWriter:
    """Creates ``<out_dir>/<UTC start>_<vehicle>/`` and writes one run into it."""

    def __init__(self, out_dir: Path, vehicle_id: str, camera_model, config: dict,
                 jpeg_quality: int = 92, sync_interval_s: float = 1.0,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.start_utc = utc_now()
        self._clock = clock
        self.start_t_ns = clock()
        out_dir = Path(out_dir)
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
            self.path = self._new_folder(out_dir, vehicle_id)
            (self.path / "frames").mkdir()
        except OSError as e:
            raise BundleError(f"{out_dir}: cannot create a bundle folder: {e.strerror or e}") from e
        self.vehicle_id = vehicle_id
        self.jpeg_quality = int(jpeg_quality)
        self._lock = threading.Lock()
        self.frame_count = 0
        self.frame_bytes = 0
        self.closed = False
        self.manifest: dict | None = None
        self._hashes: dict[str, dict] = {}     # frames: hashed from the bytes written
        self._lock_file = BundleLock(self.path)
        self._lock_file.try_acquire()           # a fresh folder: nobody else holds it
        write_atomic(self.path / "camera.yaml", yaml.safe_dump(camera_model.to_dict(), sort_keys=False))
        write_atomic(self.path / "config.yaml", yaml.safe_dump(config, sort_keys=False))
        self._frames = _AppendLog(self.path / "frames.csv", FRAMES_HEADER)
        self._speed = _AppendLog(self.path / "speed.csv", SPEED_HEADER)
        self._pose = _AppendLog(self.path / "pose.csv", POSE_HEADER)
        self._events = _AppendLog(self.path / "events.jsonl", None)
        self._logs = (self._frames, self._speed, self._pose, self._events)
        self._dir_fd = os.open(self.path / "frames", os.O_RDONLY | os.O_DIRECTORY)
        self._syncer = _PeriodicSync(self._sync_now, sync_interval_s)

    @staticmethod
    def _new_folder(out_dir: Path, vehicle_id: str) -> Path:
        stamp = utc_now().strftime("%Y%m%dT%H%M%SZ")
        base = f"{stamp}_{vehicle_id}"
        for n in range(1, 1000):
            p = out_dir / (base if n == 1 else f"{base}-{n}")
            try:
                p.mkdir()
                return p
            except FileExistsError:
                continue
        raise BundleError(f"{out_dir}: too many bundles named {base}")

    # ---- writing -----------------------------------------------------------
    def write_frame(self, frame: Frame) -> str:
        """Store one frame; returns its bundle-relative file name."""
        ok, jpg = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise BundleError(f"frame seq {frame.seq}: JPEG encoding failed")
        data = np.asarray(jpg).tobytes()
        digest = hashlib.sha256(data).hexdigest()       # ~0.1 ms for a frame; none at close
        with self._lock:
            self._check_open()
            index = self.frame_count
            name = f"{index:06d}.jpg"
            final = self.path / "frames" / name
            tmp = self.path / "frames" / f".{name}.tmp"
            try:
                with tmp.open("wb") as fh:
                    fh.write(data)
                os.replace(tmp, final)
            except OSError as e:
                tmp.unlink(missing_ok=True)
                raise self._os_error(e, final) from e
            rel = f"frames/{name}"
            self._hashes[rel] = {"sha256": digest, "bytes": len(data)}
            self._frames.write(f"{index},{frame.t_ns},{rel},{frame.seq},{frame.exposure_us:g},{frame.analogue_gain:g}\n")
            self.frame_count += 1
            self.frame_bytes += int(jpg.size)
            return rel

    def log_speed(self, odo: Odometry) -> None:
        self._append(self._speed, f"{odo.t_ns},{odo.speed_mps:.6f},{odo.distance_m:.6f}\n")

    def log_pose(self, pose: Pose) -> None:
        self._append(self._pose, f"{pose.t_ns},{pose.x_m:.6f},{pose.y_m:.6f},"
                                 f"{pose.heading_rad:.6f},{pose.cam_tilt_deg:.4f}\n")

    def log_event(self, event: str | dict, **fields: Any) -> dict:
        """Append ``{"t_ns", "utc", "event", ...}`` to events.jsonl; returns the record."""
        rec = dict(event) if isinstance(event, dict) else {"event": event}
        rec.update(fields)
        rec.setdefault("t_ns", self._clock())
        rec.setdefault("utc", utc_iso(utc_now()))
        line = json.dumps(rec, default=str, separators=(",", ":"))
        self._append(self._events, line + "\n")
        return rec

    def _append(self, logf: _AppendLog, line: str) -> None:
        with self._lock:
            self._check_open()
            try:
                logf.write(line)
            except OSError as e:
                raise self._os_error(e, logf.path) from e

    def _sync_now(self) -> None:
        # on the sync thread, without the writers' lock: close() stops this thread before
        # it closes the descriptors
        for lg in self._logs:
            lg.sync()
        os.fsync(self._dir_fd)

    @property
    def syncs(self) -> int:
        """Periodic fsyncs done so far."""
        return self._syncer.syncs

    def _check_open(self) -> None:
        if self.closed:
            raise BundleError(f"{self.path}: bundle already closed")
        if (e := self._syncer.error) is not None:
            raise self._os_error(e, self.path, "fsync") from e

    @staticmethod
    def _os_error(e: OSError, path: Path, what: str = "write") -> Exception:
        import errno
        if e.errno in (errno.ENOSPC, errno.EDQUOT):
            return DiskFullError(f"{path}: no space left on device")
        return BundleError(f"{path}: {what} failed: {e.strerror or e}")

    # ---- limits --------------------------------------------------------------
    @property
    def bytes_written(self) -> int:
        return self.frame_bytes + sum(lg.bytes for lg in self._logs)

    def check_space(self, min_free_mb: float, max_run_mb: float) -> None:
        """DiskFullError when the run folder is too full or the bundle too big."""
        if max_run_mb > 0 and self.bytes_written > max_run_mb * 1e6:
            raise DiskFullError(f"{self.path}: bundle is {self.bytes_written / 1e6:.1f} MB, "
                                f"over run.max_run_mb = {max_run_mb:g}")
        if min_free_mb > 0:
            free_mb = shutil.disk_usage(self.path).free / 1e6
            if free_mb < min_free_mb:
                raise DiskFullError(f"{self.path}: {free_mb:.1f} MB free, below run.min_free_mb = {min_free_mb:g}")

    # ---- closing -------------------------------------------------------------
    def close(self, stop_reason: str = "closed", counts: dict | None = None,
              tick: Callable[[], None] | None = None) -> dict | None:
        """Flush, fsync and write manifest.json. Idempotent; returns the manifest.

        With ``tick`` the manifest (listing every file, hashing those not hashed while
        written) is written on a helper thread while this one calls ``tick`` every 0.2 s:
        the daemon keeps its watchdog and motor heartbeats fed however long the run was."""
        with self._lock:
            if self.closed:
                return self.manifest
            self.closed = True
        self._syncer.close()
        stop_utc = utc_now()
        errors = [self._syncer.error] if self._syncer.error is not None else []
        for lg in self._logs:
            try:
                lg.close()
            except OSError as e:
                errors.append(e)
        os.close(self._dir_fd)
        meta = {"vehicle": self.vehicle_id, "start_utc": utc_iso(self.start_utc),
                "stop_utc": utc_iso(stop_utc),
                "run_time_s": round((self._clock() - self.start_t_ns) / 1e9, 3),
                "stop_reason": stop_reason,
                "counts": {"frames": self.frame_count, **(counts or {})}}
        # frames: hashed as written, trusted without a stat; the few logs are read back
        # (a few MB an hour, and whatever else appended to them is covered)
        try:
            self.manifest = _call_ticking(write_manifest, (self.path, meta, dict(self._hashes), True), tick)
        except OSError as e:
            raise self._os_error(e, self.path / "manifest.json") from e
        finally:
            self._lock_file.release()
        if errors:
            raise self._os_error(errors[0], self.path)
        return self.manifest

    def __enter__(self) -> "BundleWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close("error: " + exc_type.__name__ if exc_type else "closed")
