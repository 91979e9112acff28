"""A Ray cluster of one or more nodes on this machine, started with Ray's own command line
(``ray start --head`` and ``ray start --address ...``), as on a real cluster where each node is
another host. Used by rover-ingest when it is given no ``--ray-address`` (the bundles of the
queue share one cluster) and by the multi-node test and bench.

Each node is a ``ray start --block`` process in its own session; closing terminates it, which
stops that node's Ray processes and no other (never ``ray stop``, which stops every Ray of the
machine).
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from core.errors import ClusterError

START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 5.0


def _ray_cli() -> list[str]:
    exe = Path(sys.executable).with_name("ray")
    if exe.exists():
        return [str(exe)]
    return [sys.executable, "-c", "from ray.scripts.scripts import main; main()"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LocalCluster:
    """``cpus_per_node`` CPUs on each of ``nodes`` nodes; ``address`` is the head's HOST:PORT."""

    def __init__(self, cpus_per_node: int = 1, nodes: int = 1, port: int | None = None,
                 timeout_s: float = START_TIMEOUT_S):
        if cpus_per_node < 1 or nodes < 1:
            raise ClusterError(f"a local cluster needs at least 1 node of 1 CPU (got {nodes} x {cpus_per_node})")
        self.port = port or _free_port()
        self.address = f"127.0.0.1:{self.port}"
        self.cpus = cpus_per_node * nodes
        self._procs: list[subprocess.Popen] = []
        common = ["--block", f"--num-cpus={cpus_per_node}", "--disable-usage-stats"]
        try:
            self._start([*_ray_cli(), "start", "--head", f"--port={self.port}", "--node-ip-address=127.0.0.1",
                         "--include-dashboard=false", *common])
            self._wait(lambda: self._answers(), timeout_s, "the head node")
            for _ in range(nodes - 1):
                self._start([*_ray_cli(), "start", f"--address={self.address}", "--node-ip-address=127.0.0.1", *common])
        except BaseException:
            self.close()
            raise
        self._timeout_s = timeout_s

    def wait_for_cpus(self) -> None:
        """Block until every node has joined (a driver connected to this cluster sees all CPUs)."""
        import ray
        self._wait(lambda: ray.cluster_resources().get("CPU", 0) >= self.cpus, self._timeout_s,
                   f"{self.cpus} CPUs")

    def _start(self, argv: list[str]) -> None:
        # Ray runs its workers at niceness 15 unless told: on a shared host (a laptop, the ingest
        # host) the tiles, the backend's main work, would then wait behind every other process
        env = {"RAY_worker_niceness": "0", **os.environ}
        self._procs.append(subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                            stderr=subprocess.DEVNULL, start_new_session=True, env=env))

    def _answers(self) -> bool:
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=1.0):
                return True
        except OSError:
            return False

    def _wait(self, cond, timeout_s: float, what: str) -> None:
        t_end = time.monotonic() + timeout_s
        while not cond():
            dead = [p for p in self._procs if p.poll() is not None]
            if dead:
                raise ClusterError(f"`ray start` exited with {dead[0].returncode} before {what} was up")
            if time.monotonic() > t_end:
                raise ClusterError(f"local Ray cluster: {what} not up after {timeout_s:.0f} s")
            time.sleep(0.2)

    def close(self) -> None:
        # every node at once: each `ray start --block` stops its own node on SIGTERM, within one
        # shared deadline (after tasks from other drivers a node was seen taking over 10 s, one
        # after the other); whatever of its session is left after that is killed
        procs, self._procs = list(reversed(self._procs)), []
        for p in procs:
            if p.poll() is None:
                p.terminate()
        t_end = time.monotonic() + STOP_TIMEOUT_S
        for p in procs:
            try:
                p.wait(timeout=max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass

    def __enter__(self) -> "LocalCluster":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
