"""Motor link round-trip latency over a pseudo-terminal, against a raw pty echo.

Baseline (same run, same machine): a thread echoes every byte it reads on a pty
master; a pyserial client on the slave writes a 7-byte frame and reads 7 bytes
back. That is the floor any protocol over this pty can reach: two kernel pty
crossings, two thread wake-ups, pyserial's read path.

Measured: ``SerialMotorController`` against ``SimMotorControllerServer`` on the same
kind of pty: ``heartbeat()`` (7-byte request, 9-byte ACK) and ``read_odometry()``
(7 bytes, 20-byte ODOMETRY reply), i.e. framing, CRC, sequence matching, locking,
history and the simulated controller's work. Also the decoder's throughput on
random garbage (the cost of resynchronising). The three are measured in alternating blocks of 50 round trips in one process, so the
load of the (shared) machine weighs on each alike. Prints a JSON object last.

    .venv/bin/python -m bench.bench_motor_link [--n 2000]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import threading
import time

import numpy as np
import serial

from drivers.motor_protocol import Cmd, Decoder, encode
from drivers.motor_serial import SerialMotorController
from drivers.sim.motor_controller import SimMotorControllerServer
from drivers.sim.pty import PtyPair
from drivers.sim.vehicle import SimVehicle


def _stats_us(samples_ns: list[int]) -> dict[str, float]:
    a = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return {"p50_us": float(np.percentile(a, 50)), "p99_us": float(np.percentile(a, 99)),
            "mean_us": float(a.mean()), "n": int(a.size)}


class RawEcho:
    """A pty whose device end echoes every byte: the floor for a round trip over a pty."""

    def __init__(self) -> None:
        self.pty = PtyPair()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._echo, daemon=True)
        self._thread.start()
        self.ser = serial.Serial(self.pty.device_path, 115200, timeout=1.0)
        self.frame = encode(1, Cmd.HEARTBEAT)

    def _echo(self) -> None:
        while not self._stop.is_set():
            data = self.pty.read(0.01)
            if data:
                self.pty.write(data)

    def round_trip(self) -> None:
        self.ser.write(self.frame)
        if self.ser.read(len(self.frame)) != self.frame:
            raise RuntimeError("raw echo lost bytes")

    def close(self) -> None:
        self.ser.close()
        self._stop.set()
        self._thread.join()
        self.pty.close()


def round_trips(n: int, block: int = 50) -> dict:
    """All three measured in alternating blocks, so machine load hits each alike."""
    vehicle = SimVehicle()
    echo = RawEcho()
    samples: dict[str, list[int]] = {"raw_pty_echo": [], "heartbeat": [], "read_odometry": []}
    try:
        with SimMotorControllerServer(vehicle, seed=0) as server, \
                SerialMotorController(server.device_path, ack_timeout_s=0.1, retries=3) as client:
            calls = {"raw_pty_echo": echo.round_trip, "heartbeat": client.heartbeat,
                     "read_odometry": client.read_odometry}
            for name, call in calls.items():        # warm-up
                for _ in range(block):
                    call()
            for _ in range(max(1, n // block)):
                for name, call in calls.items():
                    out = samples[name]
                    for _ in range(block):
                        t0 = time.perf_counter_ns()
                        call()
                        out.append(time.perf_counter_ns() - t0)
            retrans = client.retransmissions
    finally:
        echo.close()
    res = {k: _stats_us(v) for k, v in samples.items()}
    res["retransmissions"] = retrans
    return res


def decoder_throughput(n_bytes: int = 2_000_000) -> dict[str, float]:
    rng = np.random.default_rng(0)
    garbage = rng.integers(0, 256, n_bytes, dtype=np.uint8).tobytes()
    frames = b"".join(encode(i & 0xFF, Cmd.ACK, b"\x04\x01") for i in range(n_bytes // 9))
    res = {}
    for name, data in (("garbage", garbage), ("valid_frames", frames)):
        d = Decoder()
        t0 = time.perf_counter()
        for i in range(0, len(data), 4096):
            d.feed(data[i:i + 4096])
        dt = time.perf_counter() - t0
        res[f"{name}_MBps"] = len(data) / dt / 1e6
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000, help="round trips per measurement")
    args = ap.parse_args(argv)
    proto = round_trips(args.n)
    base = proto["raw_pty_echo"]
    dec = decoder_throughput()
    result = {
        "machine": f"{platform.machine()} {os.cpu_count()} cpus, python {platform.python_version()}",
        "load_avg_1min": os.getloadavg()[0], **proto, "decoder": dec,
        "heartbeat_p50_ratio": proto["heartbeat"]["p50_us"] / base["p50_us"],
        "heartbeat_p99_ratio": proto["heartbeat"]["p99_us"] / base["p99_us"],
        "odometry_p50_ratio": proto["read_odometry"]["p50_us"] / base["p50_us"],
    }
    print(f"{'':16}{'p50 us':>10}{'p99 us':>10}")
    for k in ("raw_pty_echo", "heartbeat", "read_odometry"):
        print(f"{k:16}{result[k]['p50_us']:10.1f}{result[k]['p99_us']:10.1f}")
    print(f"heartbeat / raw echo: p50 x{result['heartbeat_p50_ratio']:.2f}, "
          f"p99 x{result['heartbeat_p99_ratio']:.2f}; retransmissions {proto['retransmissions']}")
    print(f"decoder: garbage {dec['garbage_MBps']:.2f} MB/s, valid frames {dec['valid_frames_MBps']:.2f} MB/s "
          f"(the link carries 0.0115 MB/s at 115200 baud)")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
