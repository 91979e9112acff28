"""The rover daemon: start-up, the main loop and the run state machine.

States: IDLE -> RUNNING -> STOPPING -> IDLE, and FAULT. The main loop captures a
frame (timestamped by the camera), and while a run is active writes it with its
pose and hands it to on-board vision (never blocking); the motor heartbeat thread
(rover.motor_loop) logs odometry to speed.csv. Any exception, a lost motor link, a
camera stall or a full disk is a fault: motors commanded to stop, the bundle closed,
the reason logged, written to events.jsonl and shown in STATUS, and the exception
re-raised so the process exits non-zero and systemd restarts it. SIGTERM/SIGINT
(:meth:`Daemon.request_shutdown`) end a run the same way but exit cleanly.
"""
from __future__ import annotations

import contextlib
import enum
import logging
import threading
import time
from pathlib import Path
from typing import Callable

from drivers.base import Frame, OperatorEvent
from drivers.factory import Hardware, open_hardware
from core.config import RoverConfig, config_to_dict
from core.errors import ModelError, MotorLinkLostError
from rover.motor_loop import MotorLoop
from rover.notify import NullNotifier, check_watchdog_margin
from rover.session import BundleWriter
from rover.vision_worker import VisionWorker, check_vision_available, make_onboard_vision

log = logging.getLogger(__name__)

HELP = "commands: start, stop, status, help"
STOP_SPEED_MPS = 0.01           # below this the vehicle counts as standing
STOP_TIMEOUT_S = 5.0            # STOPPING gives up waiting for standstill after this
SPACE_CHECK_S = 1.0


class State(str, enum.Enum):
    IDLE = "IDLE"
    RUNNING = "RUNNING"
    STOPPING = "STOPPING"
    FAULT = "FAULT"


class _Run:
    """What one active run holds."""

    def __init__(self, writer: BundleWriter, pose_estimator, worker: VisionWorker | None, start_distance_m: float,
                 start_t_ns: int):
        self.writer = writer
        self.pose = pose_estimator
        self.worker = worker
        self.start_distance_m = start_distance_m
        self.start_t_ns = start_t_ns
        self.stop_reason: str | None = None
        self.stop_t_ns = 0
        self.stop_deadline_ns = 0
        self.distance_m = 0.0
        self.last_space_check_ns = 0
        # odometry sampled before SET_SPEED was acknowledged may still show a failsafe latched
        # before the run (a restart while the controller stayed powered): not a fault
        self.motion_from_ns: int | None = None


class Daemon:
    def __init__(self, cfg: RoverConfig, notifier: NullNotifier | None = None,
                 open_devices: Callable[[RoverConfig, contextlib.ExitStack], Hardware] = open_hardware,
                 exit_after_runs: int | None = None):
        self.cfg = cfg
        self.notifier = notifier or NullNotifier()
        self._open_devices = open_devices
        self.exit_after_runs = exit_after_runs
        self.state = State.IDLE
        self.hw: Hardware | None = None
        self.motor_loop: MotorLoop | None = None
        self.ready = threading.Event()
        self.run_obj: _Run | None = None
        self.runs_done = 0
        self.bundles: list[Path] = []
        self.frames_seen = 0
        self.fault: BaseException | None = None
        self._shutdown_reason: str | None = None
        self._start_requested: str | None = None
        self._run_lock = threading.Lock()      # the heartbeat thread logs odometry into the run
        self._link_was_down = False
        self._link_losses_seen = 0             # MotorLoop.link_losses the loop has handled

    # ---- control from outside the loop (signal handlers, tools) --------------------
    def request_shutdown(self, reason: str) -> None:
        self._shutdown_reason = reason

    def request_start(self, reason: str = "requested") -> None:
        self._start_requested = reason

    # ---- status ----------------------------------------------------------------
    def status_text(self) -> str:
        parts = [f"state={self.state.value}", f"frames={self.frames_seen}"]
        r = self.run_obj
        if r is not None:
            parts += [f"run_frames={r.writer.frame_count}", f"distance_m={r.distance_m:.2f}"]
            if r.worker is not None:
                parts.append(f"vision_dropped={r.worker.dropped}")
        parts.append(f"runs={self.runs_done}")
        if self.fault is not None:
            parts.append(f"fault={type(self.fault).__name__}: {self.fault}")
        return " ".join(parts)

    def _tell(self, message: str) -> None:
        log.info("%s", message)
        self.hw.operator.notify(message)

    def _tell_detail(self, message: str) -> None:
        """One of many messages of a run (each crack the detector finds): to the operator's console,
        but logged at DEBUG, so the terminal keeps its progress line and closing summary (issue 13)."""
        log.debug("%s", message)
        self.hw.operator.notify(message)

    # ---- lifetime ----------------------------------------------------------------
    def run(self) -> int:
        """Start the devices, serve until shutdown; returns 0, or raises the fault."""
        with contextlib.ExitStack() as stack:
            try:
                self._start_up(stack)
                self._loop()
            except BaseException as e:
                self._on_fault(e)
                raise
            finally:
                self.notifier.stopping(self.status_text())
                log.info("shutting down: %s", self._shutdown_reason or self.fault or "done")
        return 0

    def _start_up(self, stack: contextlib.ExitStack) -> None:
        check_watchdog_margin(self.cfg.camera.stall_timeout_s, self.notifier.watchdog_s)
        if self.cfg.vision.enabled:
            check_vision_available()  # a missing module fails before READY, not mid-run
        self.hw = self._open_devices(self.cfg, stack)
        self.motor_loop = stack.enter_context(MotorLoop(
            self.hw.motor, self.cfg.motor.heartbeat_hz, on_odometry=self._on_odometry,
            main_loop_stale_s=max(self.cfg.motor.main_loop_stale_s, 2 * self.cfg.camera.stall_timeout_s + 1.0),
            reconnect_s=self.cfg.motor.reconnect_s))
        self.notifier.ready(self.status_text())
        self.ready.set()
        log.info("ready: camera, motor link and operator input are up")
        if self.cfg.run.autostart:
            self.request_start("autostart")

    def _loop(self) -> None:
        cam_timeout_s = self.cfg.camera.stall_timeout_s
        while True:
            self.motor_loop.tick()
            # every iteration: a ping rate-limited to half WatchdogSec plus a capture
            # waiting stall_timeout_s could outlast WatchdogSec
            self.notifier.watchdog(force=True)
            self.motor_loop.raise_if_failed()
            self._watch_motor_link()
            if self.run_obj is not None and self.run_obj.worker is not None:
                self.run_obj.worker.raise_if_failed()
            if self._shutdown_reason is not None:
                if self.run_obj is not None:
                    self._begin_stop(self._shutdown_reason)
                    self._finish_run()
                return
            for ev in self.hw.operator.poll():
                self._on_operator(ev)
            if self._start_requested is not None and self.state == State.IDLE:
                self._start_run(self._start_requested)
            self._start_requested = None
            frame = self.hw.camera.capture(cam_timeout_s)
            self.frames_seen += 1
            if self.run_obj is not None:
                self._record(frame)
            self.notifier.status(self.status_text())
            if self.exit_after_runs is not None and self.runs_done >= self.exit_after_runs \
                    and self.state == State.IDLE:
                self._shutdown_reason = f"{self.runs_done} run(s) done"
                return

    # ---- operator ------------------------------------------------------------------
    def _on_operator(self, ev: OperatorEvent) -> None:
        reply = ev.reply or self.hw.operator.notify
        log.info("operator %s from %s in state %s", ev.action, ev.source, self.state.value)
        a = ev.action
        if a == "toggle":
            a = "start" if self.state == State.IDLE else "stop"
        if a == "start":
            if self.state == State.IDLE:
                self._start_requested = f"{ev.source} start"
            else:
                reply(f"error: cannot start, state is {self.state.value}")
        elif a in ("stop", "stop_now"):
            if self.run_obj is None:
                reply(f"error: no run to stop, state is {self.state.value}")
            else:
                self._begin_stop(f"{ev.source} {a}")
                if a == "stop_now":
                    self._finish_run()
        elif a == "status":
            reply(self.status_text())
        elif a == "help":
            reply(HELP)
        else:
            reply(f"error: unknown action {a!r}; {HELP}")

    # ---- runs ----------------------------------------------------------------------
    def _start_run(self, reason: str) -> None:
        import shutil
        out = self.cfg.run.out_dir
        out.mkdir(parents=True, exist_ok=True)
        free_mb = shutil.disk_usage(out).free / 1e6
        if free_mb < self.cfg.run.min_free_mb:
            self._tell(f"error: cannot start, {free_mb:.0f} MB free in {out} (run.min_free_mb = "
                       f"{self.cfg.run.min_free_mb:g})")
            return
        if self.motor_loop.link_down:
            self._tell("error: cannot start, the motor link is down")
            return
        reset = getattr(self.hw.motor, "reset_odometry", None)
        if callable(reset):
            reset()         # distances in speed.csv then start near 0
        start_odo = self.hw.motor.read_odometry()
        model = self.hw.camera.camera_model()
        writer = BundleWriter(out, self.cfg.vehicle.id, model, config_to_dict(self.cfg),
                              jpeg_quality=self.cfg.camera.jpeg_quality)
        # from here on a failure is a fault of this run: _on_fault closes the bundle
        self.run_obj = _Run(writer, self.hw.new_pose_estimator(), None, start_odo.distance_m, start_odo.t_ns)
        self._set_state(State.RUNNING, reason)
        self.run_obj.worker = self._start_vision(writer, model)
        self._keep_alive()          # loading the detector model may take seconds
        self.hw.motor.set_speed(self.cfg.run.speed_mps)       # returns once acknowledged
        self.run_obj.motion_from_ns = time.monotonic_ns()
        self._tell(f"run started: {writer.path}")

    def _start_vision(self, writer: BundleWriter, model) -> VisionWorker | None:
        try:
            consumer = make_onboard_vision(self.cfg, writer.path, model, writer.log_event, self._tell_detail)
        except ModelError as e:
            # the detector model is unusable: record without vision, and say so everywhere
            writer.log_event("note", message=f"on-board vision off for this run: {e}")
            self._tell(f"warning: on-board vision off for this run: {e}")
            return None
        if consumer is None:
            return None
        return VisionWorker(consumer, self.cfg.run.vision_queue, writer.log_event)

    def _record(self, frame: Frame) -> None:
        r = self.run_obj
        if frame.t_ns < r.start_t_ns:
            return          # exposed before the run started
        if self._link_was_down or self.motor_loop.link_losses != self._link_losses_seen:
            # no odometry and a vehicle stopped by the failsafe: nothing worth recording
            if self.state == State.STOPPING and time.monotonic_ns() > r.stop_deadline_ns:
                self._finish_run()
            return
        sample_t_ns = self.motor_loop.latest.t_ns
        odo = self.motor_loop.odometry_at(frame.t_ns)
        trusted = r.motion_from_ns is not None and sample_t_ns >= r.motion_from_ns
        if self.state == State.RUNNING and trusted and not odo.motors_enabled:
            raise MotorLinkLostError("motor controller failsafe stopped the motors during the run")
        r.distance_m = odo.distance_m - r.start_distance_m
        pose = r.pose.update(odo)
        r.writer.write_frame(frame)
        r.writer.log_pose(pose)
        if r.worker is not None:
            r.worker.submit(frame, odo, pose)
        now = time.monotonic_ns()
        if now - r.last_space_check_ns >= SPACE_CHECK_S * 1e9 or self.cfg.run.max_run_mb > 0:
            r.last_space_check_ns = now
            r.writer.check_space(self.cfg.run.min_free_mb, self.cfg.run.max_run_mb)
        if self.state == State.RUNNING and 0 < self.cfg.run.distance_m <= r.distance_m:
            self._begin_stop("distance reached")
        if self.state == State.STOPPING:
            latest = self.motor_loop.latest
            standing = latest.t_ns > r.stop_t_ns and abs(latest.speed_mps) < STOP_SPEED_MPS
            if standing or now > r.stop_deadline_ns:
                self._finish_run()

    def _on_odometry(self, odo) -> None:
        with self._run_lock:
            r = self.run_obj
            if r is not None and odo.t_ns >= r.start_t_ns:
                r.writer.log_speed(odo)

    def _begin_stop(self, reason: str) -> None:
        r = self.run_obj
        if r.stop_reason is None:
            r.stop_reason = reason
            r.stop_t_ns = time.monotonic_ns()
            r.stop_deadline_ns = r.stop_t_ns + int(STOP_TIMEOUT_S * 1e9)
        try:
            self.hw.motor.stop()
        except MotorLinkLostError as e:
            if self.cfg.motor.reconnect_s <= 0:
                raise
            # the heartbeat thread sees the same loss and retries; the failsafe stops the motors
            log.warning("stop command not delivered (%s): the controller's failsafe stops the motors", e)
        if self.state == State.RUNNING:
            self._set_state(State.STOPPING, reason)

    def _finish_run(self, fault: BaseException | None = None) -> None:
        r = self.run_obj
        counts = {}
        try:
            if r.worker is not None:
                r.worker.close(tick=self._keep_alive)
                counts = {"vision_submitted": r.worker.submitted, "vision_dropped": r.worker.dropped}
        finally:
            with self._run_lock:
                self.run_obj = None
            state = State.FAULT if fault is not None else State.IDLE
            reason = f"fault: {type(fault).__name__}: {fault}" if fault else r.stop_reason
            self._set_state(state, reason, writer=r.writer)
            r.writer.close(reason, counts, tick=self._keep_alive)
            self.runs_done += 1
            self.bundles.append(r.writer.path)
            log.info("bundle closed: %s (%d frames, %.2f m)", r.writer.path, r.writer.frame_count, r.distance_m)

    def _watch_motor_link(self) -> None:
        """Say when the motor link goes down and comes back; resume (or stop) the run then."""
        losses = self.motor_loop.link_losses      # read before link_down: a loss counts first
        down = self.motor_loop.link_down
        r = self.run_obj
        if losses != self._link_losses_seen and not self._link_was_down:
            # down now, or down and back within one loop iteration: handled the same
            self._link_losses_seen = losses
            self._link_was_down = True
            msg = (f"motor link down: the controller's failsafe stops the motors; retrying for "
                   f"{self.cfg.motor.reconnect_s:g} s")
            if r is not None:
                r.writer.log_event("motor_link_down", message=msg)
            self._tell(f"warning: {msg}")
        self._link_losses_seen = losses
        if down or not self._link_was_down:
            return
        self._link_was_down = False
        if r is not None:
            r.writer.log_event("motor_link_restored")
        self._tell("motor link back")
        if r is not None and self.state == State.RUNNING:
            self.hw.motor.set_speed(self.cfg.run.speed_mps)     # the failsafe latched: drive again
            r.motion_from_ns = time.monotonic_ns()
        elif r is not None:
            self.hw.motor.stop()

    def _keep_alive(self) -> None:
        self.motor_loop.tick()
        self.notifier.watchdog(force=True)

    def _set_state(self, state: State, reason: str, writer: BundleWriter | None = None) -> None:
        old, self.state = self.state, state
        writer = writer or (self.run_obj.writer if self.run_obj else None)
        if writer is not None and not writer.closed:
            writer.log_event("state", state=state.value, previous=old.value, reason=reason)
        log.info("state %s -> %s (%s)", old.value, state.value, reason)
        self.notifier.status(self.status_text(), force=True)
        if self.hw is not None:
            self.hw.operator.notify(f"state {state.value}: {reason}")

    # ---- faults ----------------------------------------------------------------------
    def _on_fault(self, e: BaseException) -> None:
        """Stop the motors, close the bundle, say why. Each step is tried even if one before
        failed; their own failures are logged, and ``e`` is what propagates."""
        self.fault = e
        log.error("FAULT: %s: %s", type(e).__name__, e)
        if self.hw is not None:
            # if the link itself is what failed, the controller's failsafe stops the motors
            self._attempt("stop command", self.hw.motor.stop)
        r = self.run_obj
        if r is not None:
            if not r.writer.closed:
                self._attempt("fault event", r.writer.log_event, "fault", error=type(e).__name__, message=str(e))
            r.stop_reason = r.stop_reason or f"fault: {type(e).__name__}"
            # e.g. no space left for the manifest: `rover bundle repair` writes it later
            self._attempt("closing the bundle", self._finish_run, fault=e)
        self.state = State.FAULT
        self._attempt("STATUS", self.notifier.status, self.status_text(), force=True)
        if self.hw is not None:
            self._attempt("telling the operator", self.hw.operator.notify, f"FAULT: {type(e).__name__}: {e}")

    @staticmethod
    def _attempt(what: str, fn, *args, **kwargs) -> None:
        try:
            fn(*args, **kwargs)
        except Exception as err:
            log.error("after the fault, %s failed: %s: %s", what, type(err).__name__, err)
