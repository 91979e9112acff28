"""Links that come and go (issue 15, item 6): the motor link retried with back-off (motors
stopped by the controller's failsafe meanwhile, the run resumed when it is back, closed
cleanly when it is not), a USB controller found again behind its /dev/serial/by-id link,
and the operator's console hung up under a running daemon."""
import time

from daemon_support import DaemonThread, fast_config
from drivers.console import ConsoleClient
from drivers.motor_serial import SerialMotorController
from drivers.sim.motor_controller import SimMotorControllerServer
from drivers.sim.pty import PtyPair
from drivers.sim.vehicle import SimVehicle
from core.bundle import BundleReader
from rover.bundle_check import check_bundle
from rover.daemon import State
from core.errors import MotorLinkLostError
from rover.motor_loop import MotorLoop


def _events(bundle):
    return [e["event"] for e in BundleReader(bundle).events()]


def test_motor_link_cut_then_back_stops_then_resumes_the_run(tmp_path):
    cfg = fast_config(tmp_path, motor={"failsafe_timeout_s": 0.3, "reconnect_s": 30.0})
    with DaemonThread(cfg) as dt:
        dt.hw.sim.button.tap(0.1)
        dt.wait_for(lambda: dt.daemon.run_obj is not None and dt.daemon.run_obj.writer.frame_count >= 3,
                    what="a run")
        bundle = dt.daemon.run_obj.writer.path
        server, vehicle = dt.hw.sim.motor_server, dt.hw.sim.vehicle
        dt.wait_for(lambda: vehicle.state_at().speed_mps > 1.0, what="driving")
        server.sever()
        dt.wait_for(lambda: dt.daemon.motor_loop.link_down, what="the link seen down")
        dt.wait_for(lambda: vehicle.state_at().speed_mps == 0.0, what="the failsafe stopping the vehicle")
        assert dt.daemon.state == State.RUNNING and dt.error is None
        server.restore()
        dt.wait_for(lambda: not dt.daemon.motor_loop.link_down, what="the link back")
        dt.wait_for(lambda: vehicle.state_at().speed_mps > 1.0, what="driving again")
        dt.hw.sim.button.tap(0.1)
        dt.wait_for(lambda: dt.daemon.state == State.IDLE, what="the run stopped")
    assert dt.error is None and dt.daemon.fault is None
    assert server.failsafe_trips >= 1
    ev = _events(bundle)
    assert ev.index("motor_link_down") < ev.index("motor_link_restored")
    assert check_bundle(bundle) == []
    assert BundleReader(bundle).manifest()["stop_reason"] == "button stop"


def test_motor_link_that_does_not_come_back_closes_the_run_cleanly(tmp_path):
    cfg = fast_config(tmp_path, motor={"failsafe_timeout_s": 0.3, "reconnect_s": 1.0})
    with DaemonThread(cfg) as dt:
        dt.hw.sim.button.tap(0.1)
        dt.wait_for(lambda: dt.daemon.run_obj is not None and dt.daemon.run_obj.writer.frame_count >= 3,
                    what="a run")
        bundle = dt.daemon.run_obj.writer.path
        dt.hw.sim.motor_server.sever()
        dt.join()
    assert isinstance(dt.error, MotorLinkLostError) and "not back within 1 s" in str(dt.error)
    assert check_bundle(bundle) == []
    assert "motor_link_down" in _events(bundle)
    assert BundleReader(bundle).manifest()["stop_reason"].startswith("fault: MotorLinkLostError")


def test_usb_controller_reenumerated_is_found_again_behind_its_by_id_link(tmp_path):
    vehicle = SimVehicle(seed=1)
    by_id = tmp_path / "usb-Basicmicro_Roboclaw-if00"
    first = SimMotorControllerServer(vehicle, failsafe_timeout_s=1.0)
    by_id.symlink_to(first.device_path)
    motor = SerialMotorController(str(by_id), ack_timeout_s=0.05, retries=1)
    second = None
    try:
        with MotorLoop(motor, 20.0, reconnect_s=30.0) as loop:
            polls = loop.polls
            while loop.polls < polls + 3:
                loop.tick()
                time.sleep(0.02)
            first.close()                   # unplugged: the port's reads and writes fail
            while not loop.link_down:
                loop.tick()
                time.sleep(0.02)
            second = SimMotorControllerServer(vehicle, failsafe_timeout_s=1.0)    # a new ttyUSB name
            tmp = tmp_path / "new-link"
            tmp.symlink_to(second.device_path)
            tmp.replace(by_id)                                      # udev updates the by-id link
            deadline = time.monotonic() + 30
            while loop.link_down and time.monotonic() < deadline:
                loop.tick()
                time.sleep(0.02)
            loop.raise_if_failed()
            assert not loop.link_down and loop.link_losses == 1
            polls = loop.polls
            while loop.polls < polls + 3:
                loop.tick()
                time.sleep(0.02)
            loop.raise_if_failed()
        assert motor.reopens == 1
        assert any(c.command == "GET_ODOMETRY" for c in second.history)
    finally:
        motor.close()
        first.close()
        if second is not None:
            second.close()


def test_console_hung_up_under_a_running_daemon_keeps_the_run_and_comes_back(tmp_path):
    link = tmp_path / "ttyGS0"
    first = PtyPair()
    link.symlink_to(first.device_path)
    client = ConsoleClient(first)
    cfg = fast_config(tmp_path, operator={"button": {"backend": "mock", "hold_s": 0.6},
                                          "console": {"backend": "serial", "port": str(link)}})
    with DaemonThread(cfg) as dt:
        client.send("start")
        dt.wait_for(lambda: dt.daemon.run_obj is not None and dt.daemon.run_obj.writer.frame_count >= 3,
                    what="a run started from the console")
        bundle = dt.daemon.run_obj.writer.path
        client.close()
        first.close()                       # the operator pulls the USB cable: the port hangs up
        frames = dt.daemon.run_obj.writer.frame_count
        dt.wait_for(lambda: dt.daemon.run_obj.writer.frame_count >= frames + 10, what="the run going on")
        assert dt.daemon.state == State.RUNNING and dt.error is None
        with PtyPair() as second:           # plugged in again
            tmp = tmp_path / "ttyGS0.new"
            tmp.symlink_to(second.device_path)
            tmp.replace(link)
            client = ConsoleClient(second)
            replies = []

            def answered():
                client.send("status")
                replies.extend(client.read_lines(timeout_s=0.3))
                return any("state=RUNNING" in r for r in replies)

            dt.wait_for(answered, what="the console answering again")
            client.send("stop")
            dt.wait_for(lambda: dt.daemon.state == State.IDLE, what="the run stopped from the console")
            client.close()
    assert dt.error is None
    assert check_bundle(bundle) == []
    assert BundleReader(bundle).manifest()["stop_reason"] == "console stop"
