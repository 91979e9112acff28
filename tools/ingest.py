"""``rover-ingest``: the backend's ingest server for rover bundles (tus 1.0), plus its rover-hfr worker.

    rover-ingest --data DIR --host 127.0.0.1 --port P --tokens FILE
                 [--expire-hours H] [--hfr-command CMD] [--max-bundle-mb N]
                 [--max-disk-mb N] [--min-free-mb N] [--no-worker] [--config FILE]
                 [--engine local|ray] [--ray-address auto|HOST:PORT] [--ray-workers N] [--concurrency K]

Every option is a key of ``--config`` (YAML, the fields of
:class:`rover.upload.server.IngestConfig`: ``engine: ray``, ``ray_address: auto``, ...); the
options are built from those fields and override the file. SIGTERM or SIGINT stops it cleanly.
"""
from __future__ import annotations

import argparse
import asyncio
import gc
import logging
import signal
import subprocess
import sys

from aiohttp import web

from core.errors import RoverError
from rover.upload.options import CLI_SOURCE, add_config_options, config_from
from rover.upload.server import IngestConfig, IngestServer
from rover.upload.tokens import TokenStore
from rover.upload.worker import engine_argv, engine_plan


log = logging.getLogger("rover.ingest")
WORKER_CHECK_S = 2.0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rover-ingest", description=__doc__.split("\n")[0].strip("`"))
    ap.add_argument("--config", help="YAML file with the same keys as the options (data, port, engine, ...)")
    # one option per key of IngestConfig, typed and described by its field: one schema for both
    add_config_options(ap, IngestConfig)
    ap.add_argument("-v", "--verbose", action="store_true")
    return ap


def config_from_args(args: argparse.Namespace) -> IngestConfig:
    return config_from(IngestConfig, args.config, args)


def start_worker(cfg: IngestConfig, engine_args: list[str] = ()) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "rover.upload.worker", "--data", str(cfg.data),
                             "--hfr-command", cfg.hfr_command, "--watch-parent", *engine_args])


def worker_engine_argv(cfg: IngestConfig, source: str) -> list[str]:
    """The worker's engine options; a Ray address that does not answer is refused at start-up."""
    engine_plan(cfg, source)
    return engine_argv(cfg)


async def serve(cfg: IngestConfig, tokens: TokenStore, engine_argv: list[str] = ()) -> None:
    with IngestServer(cfg, tokens) as server:
        await _serve(server, cfg, list(engine_argv))


async def _serve(server: IngestServer, cfg: IngestConfig, engine_argv: list[str] = ()) -> None:
    # keep-alive idle time as short as the header deadline: an idle connection is a held descriptor
    runner = web.AppRunner(server.app(), access_log=None, keepalive_timeout=cfg.header_timeout_s,
                           max_line_size=8190, max_field_size=8190)
    worker = None
    listener = None
    try:
        await runner.setup()
        listener = await server.listen(runner, cfg.host, cfg.port)
        if cfg.worker:
            worker = start_worker(cfg, engine_argv)
        port = listener.port
        # the imports' and the set-up's objects live as long as the process: out of every full
        # collection, which otherwise scans them each time (tens of ms that hold every request)
        gc.collect()
        gc.freeze()
        print(f"rover-ingest: listening on http://{cfg.host}:{port} data={cfg.data}", flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        while not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), WORKER_CHECK_S)
            except asyncio.TimeoutError:
                if worker is not None and worker.poll() is not None:
                    # the queue is in SQLite: a fresh worker carries on where this one died
                    log.warning("rover-hfr worker exited with %s; starting it again", worker.returncode)
                    worker = start_worker(cfg, engine_argv)
    finally:
        if listener is not None:
            listener.close()
        await server.guard.stop()
        await runner.cleanup()
        if worker is not None:
            worker.terminate()
            try:
                worker.wait(timeout=15)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = config_from_args(args)
        worker_argv = worker_engine_argv(cfg, args.config or CLI_SOURCE)
        tokens = TokenStore.load(cfg.tokens)
        asyncio.run(serve(cfg, tokens, worker_argv))
    except (RoverError, OSError) as e:
        print(f"rover-ingest: error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
