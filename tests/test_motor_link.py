"""The motor link end to end: SerialMotorController <-> pty <-> SimMotorControllerServer -> SimVehicle."""
from __future__ import annotations

import contextlib
import os
import threading
import time

import pytest
import serial

from drivers.motor_protocol import Cmd, Status, encode
from drivers.motor_serial import MotorCommandRefusedError, SerialMotorController
from drivers.sim.motor_controller import SimMotorControllerServer
from drivers.sim.vehicle import SimVehicle
from core.config import SimMotorConfig
from core.errors import MotorLinkLostError, ProtocolError, SerialLinkError


def wait_for(cond, timeout_s: float, step_s: float = 0.005) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step_s)
    return cond()


@contextlib.contextmanager
def open_link(failsafe_timeout_s: float = 0.3, ack_timeout_s: float = 0.05):
    cfg = SimMotorConfig(accel_mps2=5.0, odometry_scale_bias=0.015, odometry_noise_mps=0.002)
    vehicle = SimVehicle(cfg)
    with SimMotorControllerServer(vehicle, cfg, failsafe_timeout_s=failsafe_timeout_s, seed=1) as server:
        with SerialMotorController(server.device_path, ack_timeout_s=ack_timeout_s, retries=2) as client:
            yield vehicle, server, client


@pytest.fixture
def link():
    with open_link() as parts:
        yield parts


@pytest.fixture
def patient_link():
    """Ack timeout and failsafe far above any scheduling stall of a loaded machine: for the tests
    that assert an exact exchange with no retransmission (a starved 50 ms ack is a legal retry)."""
    with open_link(failsafe_timeout_s=3.0, ack_timeout_s=2.0) as parts:
        yield parts


def test_full_exchange(patient_link):
    vehicle, server, client = patient_link
    assert server.device_path.startswith("/dev/pts/")
    client.reset_odometry()
    client.set_speed(0.5)
    client.heartbeat()
    time.sleep(0.2)
    odo = client.read_odometry()
    assert odo.motors_enabled and not client.failsafe_tripped
    assert 0.45 < odo.speed_mps < 0.55
    assert odo.distance_m > 0.03
    client.stop()
    assert wait_for(lambda: vehicle.state_at().speed_mps == 0.0, 10.0)
    got = [r.command for r in server.history]
    assert got == ["RESET_ODOMETRY", "SET_SPEED", "HEARTBEAT", "GET_ODOMETRY", "STOP"]
    assert server.history[1].args == (0.5,)
    hist = client.history
    assert [r.command for r in hist] == ["reset", "set_speed", "heartbeat", "odometry", "stop"]
    assert all(r.acked for r in hist) and hist[1].args == (0.5,)
    assert [r.t_ns for r in hist] == sorted(r.t_ns for r in hist)
    assert client.retransmissions == 0


def test_failsafe_stops_the_vehicle_when_the_client_goes_silent(link):
    vehicle, server, client = link
    client.set_speed(0.5)
    assert wait_for(lambda: vehicle.state_at().speed_mps == 0.5, 10.0)
    assert wait_for(lambda: server.failsafe_trips == 1, 10.0)
    waited_s = (server.failsafe_trip_t_ns[0] - server.history[-1].t_ns) * 1e-9
    assert 0.3 <= waited_s < 0.3 + 0.2       # slack: thread scheduling on a loaded machine
    assert wait_for(lambda: vehicle.state_at().speed_mps == 0.0, 10.0)
    # latched: heartbeats do not clear it, the next SET_SPEED does
    client.heartbeat()
    assert client.failsafe_tripped
    odo = client.read_odometry()
    assert not odo.motors_enabled and odo.speed_mps == 0.0
    client.set_speed(0.2)
    assert not client.failsafe_tripped
    assert server.status == Status.MOTORS_ENABLED
    assert server.failsafe_trips == 1


def test_heartbeats_keep_the_failsafe_from_tripping(link):
    vehicle, server, client = link
    client.set_speed(0.5)
    end = time.monotonic() + 0.8
    while time.monotonic() < end:
        client.heartbeat()
        time.sleep(0.1)
    assert server.failsafe_trips == 0
    assert vehicle.state_at().speed_mps == 0.5


def test_severed_link_raises_after_retries_and_the_controller_stops(link):
    vehicle, server, client = link
    client.set_speed(0.5)
    server.sever()
    t0 = time.monotonic()
    with pytest.raises(MotorLinkLostError, match="HEARTBEAT after 3 tries"):
        client.heartbeat()
    assert time.monotonic() - t0 >= 3 * 0.05
    assert client.retransmissions == 2
    assert client.history[-1].command == "heartbeat" and not client.history[-1].acked
    assert wait_for(lambda: vehicle.state_at().speed_mps == 0.0, 10.0)
    assert server.failsafe_trips == 1
    server.restore()
    client.heartbeat()          # the link comes back without reopening anything
    assert client.failsafe_tripped


def test_garbage_from_the_controller_is_skipped(link):
    _, server, client = link
    server.inject_garbage(b"\x00\xff\xaa\x55\x10\x01\x80noise\xaa\xaa\x55")
    odo = client.read_odometry()
    assert odo.speed_mps == 0.0
    server.inject_garbage(os.urandom(300))
    for _ in range(5):
        client.heartbeat()
    assert client.decoder_stats["dropped_bytes"] >= 300
    # a well-formed reply to a sequence number nobody asked for is ignored too
    server.inject_garbage(encode(200, Cmd.ACK, b"\x04\x01"))
    client.heartbeat()
    assert client.stale_replies >= 1


def test_garbage_to_the_controller_is_skipped(link):
    vehicle, server, client = link
    with serial.Serial(server.device_path, 115200) as noise:
        noise.write(b"\xaa\x55\x04\x01\x01junk-junk" + os.urandom(200) + b"\xaa")
        noise.flush()
        assert wait_for(lambda: server.decoder_stats["dropped_bytes"] >= 200, 10.0)
    client.set_speed(0.25)      # exact in float32
    assert wait_for(lambda: vehicle.state_at().speed_mps == 0.25, 10.0)
    assert server.history[-1].command == "SET_SPEED"


def test_odometry_bias_is_visible_against_vehicle_truth():
    cfg = SimMotorConfig(accel_mps2=10.0, odometry_scale_bias=0.02, odometry_noise_mps=0.0)
    vehicle = SimVehicle(cfg)
    with SimMotorControllerServer(vehicle, cfg, seed=3) as server, \
            SerialMotorController(server.device_path) as client:
        client.set_speed(2.0)
        time.sleep(0.25)
        client.heartbeat()
        time.sleep(0.25)
        client.stop()
        assert wait_for(lambda: vehicle.state_at().speed_mps == 0.0, 10.0)
        odo = client.read_odometry()
        truth = vehicle.state_at().distance_m
    assert truth > 0.6
    assert odo.distance_m / truth == pytest.approx(1.02, abs=0.003)


def test_refused_commands_raise_a_clear_error(link):
    _, server, client = link
    with pytest.raises(MotorCommandRefusedError, match="OUT_OF_RANGE"):
        client.set_speed(50.0)
    with pytest.raises(ProtocolError, match="finite"):
        client.set_speed(float("inf"))
    assert [r.command for r in server.history] == ["SET_SPEED"]     # inf never left the client
    assert [(r.command, r.acked) for r in client.history] == [("set_speed", False)]


def test_unknown_command_and_bad_payload_are_nacked():
    vehicle = SimVehicle()
    with SimMotorControllerServer(vehicle) as server, serial.Serial(server.device_path, timeout=0.5) as raw:
        from drivers.motor_protocol import Decoder, NackCode, parse_ack
        raw.write(encode(1, 0x42) + encode(2, Cmd.HEARTBEAT, b"\x01") + encode(3, Cmd.SET_SPEED, b"\x00"))
        d, got = Decoder(), []
        end = time.monotonic() + 1.0
        while len(got) < 3 and time.monotonic() < end:
            got += d.feed(raw.read(max(1, raw.in_waiting)))
    assert [(p.seq, p.cmd) for p in got] == [(1, Cmd.NACK), (2, Cmd.NACK), (3, Cmd.NACK)]
    assert [parse_ack(p.payload) for p in got] == [(0x42, NackCode.UNKNOWN_COMMAND),
                                                   (Cmd.HEARTBEAT, NackCode.BAD_PAYLOAD),
                                                   (Cmd.SET_SPEED, NackCode.BAD_PAYLOAD)]


def test_thread_safe_under_concurrent_callers(patient_link):
    _, server, client = patient_link
    errors: list[BaseException] = []

    def hammer(fn):
        try:
            for _ in range(40):
                fn()
        except BaseException as e:      # collected and re-raised by the assertion below
            errors.append(e)

    threads = [threading.Thread(target=hammer, args=(f,)) for f in
               (client.heartbeat, client.read_odometry, lambda: client.set_speed(0.1))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert len(client.history) == 120 and all(r.acked for r in client.history)
    assert client.retransmissions == 0


def test_history_is_bounded():
    vehicle = SimVehicle()
    with SimMotorControllerServer(vehicle) as server, \
            SerialMotorController(server.device_path, history_len=5) as client:
        for _ in range(12):
            client.heartbeat()
        assert len(client.history) == 5


def test_close_stops_the_motors_and_refuses_further_use():
    cfg = SimMotorConfig(accel_mps2=10.0)
    vehicle = SimVehicle(cfg)
    with SimMotorControllerServer(vehicle, cfg) as server:
        client = SerialMotorController(server.device_path)
        client.set_speed(0.4)
        client.close()
        assert server.history[-1].command == "STOP"
        with pytest.raises(SerialLinkError, match="closed"):
            client.heartbeat()
        client.close()      # idempotent


def test_close_with_a_dead_controller_does_not_raise():
    vehicle = SimVehicle()
    server = SimMotorControllerServer(vehicle)
    client = SerialMotorController(server.device_path, ack_timeout_s=0.02, retries=0)
    server.sever()
    client.close()
    server.close()


def test_missing_port_is_a_clear_error():
    with pytest.raises(SerialLinkError, match="/dev/does-not-exist"):
        SerialMotorController("/dev/does-not-exist")


def test_port_already_in_use_is_a_clear_error(link):
    _, server, _ = link
    with pytest.raises(SerialLinkError, match="cannot open"):
        SerialMotorController(server.device_path)


def test_failsafe_is_armed_by_the_first_valid_packet():
    vehicle = SimVehicle()
    with SimMotorControllerServer(vehicle, failsafe_timeout_s=0.1) as server:
        time.sleep(0.25)                # powered up, nobody connected yet: nothing to stop
        assert server.failsafe_trips == 0
        with SerialMotorController(server.device_path) as client:
            client.heartbeat()
            assert wait_for(lambda: server.failsafe_trips == 1, 10.0)


def test_retransmission_recovers_a_briefly_cut_link():
    vehicle = SimVehicle()
    with SimMotorControllerServer(vehicle) as server, \
            SerialMotorController(server.device_path, ack_timeout_s=0.05, retries=8) as client:
        server.sever()
        threading.Timer(0.12, server.restore).start()
        client.heartbeat()              # lost tries are re-sent until the wire is back
        assert client.retransmissions >= 2
        assert client.history[-1].acked
        assert [r.command for r in server.history] == ["HEARTBEAT"]   # executed once: earlier tries were lost
