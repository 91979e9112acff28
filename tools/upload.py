"""``rover-upload``: deliver a session bundle to the ingest server over tus 1.0, resumably.

    rover-upload BUNDLE --to URL [--token-file F] [--bandwidth-kbps N] [--chunk-mb N]
                 [--parallel N] [--delete-after-confirm] [--quiet]
    rover-upload --pending RUNS_DIR --to URL ...     # every closed, undelivered bundle

Exit status: 0 delivered (or nothing to do), 1 error, 75 server unreachable (try later;
what the systemd timer expects when there is no network).
"""
from __future__ import annotations

import argparse
import asyncio
import sys
from pathlib import Path
from urllib.parse import urljoin

import aiohttp

from core.bundle import MANIFEST
from rover.bundle_repair import repair_if_abandoned
from core.errors import RoverError, UploadError
from rover.upload.client import BundleUploader
from rover.upload.local import delete_delivered
from rover.upload.state import load_state
from rover.upload.tokens import read_token_file

EX_TEMPFAIL = 75
DEFAULT_TOKEN_FILE = "/etc/rover/upload.token"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="rover-upload", description="Upload a rover bundle to the ingest server (tus 1.0)")
    ap.add_argument("bundle", type=Path, help="bundle folder (or, with --pending, the runs folder)")
    ap.add_argument("--to", required=True, metavar="URL", help="ingest server, e.g. http://backend:8470")
    ap.add_argument("--token-file", default=DEFAULT_TOKEN_FILE, help=f"file holding this vehicle's token (default {DEFAULT_TOKEN_FILE})")
    ap.add_argument("--bandwidth-kbps", type=float, default=0.0, help="limit in kilobits per second; 0 = none")
    ap.add_argument("--chunk-mb", type=float, default=4.0, help="PATCH chunk size in MiB (the most an interruption re-sends)")
    ap.add_argument("--parallel", type=int, default=1,
                    help="files sent at once: hides network latency, but an interruption may cost that many chunks")
    ap.add_argument("--max-failures", type=int, default=10, help="consecutive failed attempts before giving up")
    ap.add_argument("--delete-after-confirm", action="store_true",
                    help="after the server confirmed every sha256, delete the content files (manifest.json and upload.json stay)")
    ap.add_argument("--pending", action="store_true", help="BUNDLE is a runs folder: upload every closed bundle not yet delivered")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    return ap


def pending_bundles(runs: Path) -> list[Path]:
    """Closed bundles (manifest written) not yet delivered, oldest first."""
    if not runs.is_dir():
        raise UploadError(f"{runs}: not a folder")
    out = []
    for d in sorted(p for p in runs.iterdir() if p.is_dir() and not p.name.startswith(".")):
        if not (d / MANIFEST).is_file():
            # a run still being written (its writer holds the folder lock) waits; one whose
            # writer died before the manifest is repaired here, or it would wait forever
            try:
                actions = repair_if_abandoned(d)
            except RoverError as e:
                print(f"rover-upload: error: {d}: cannot repair the abandoned bundle: {e}", file=sys.stderr)
                continue
            if actions is None:
                continue
            print(f"repaired abandoned bundle {d.name}: {'; '.join(actions)}", file=sys.stderr)
        try:
            st = load_state(d)
        except RoverError:
            out.append(d)       # upload_one reports it; the others still go
            continue
        if st is None or not st.delivered:
            out.append(d)
    return out


async def _reachable(url: str) -> bool:
    try:
        timeout = aiohttp.ClientTimeout(total=10)
        async with aiohttp.ClientSession(timeout=timeout) as http:
            async with http.options(urljoin(url.rstrip("/") + "/", "files/")) as resp:
                return resp.status < 500
    except (aiohttp.ClientError, asyncio.TimeoutError, OSError):
        return False


def upload_one(bundle: Path, args: argparse.Namespace, token: str) -> None:
    up = BundleUploader(bundle, args.to, token, chunk_bytes=max(1, int(args.chunk_mb * (1 << 20))),
                        bandwidth_bps=args.bandwidth_kbps * 1000 / 8 if args.bandwidth_kbps > 0 else None,
                        max_failures=args.max_failures, parallel=args.parallel, progress=not args.quiet and sys.stderr.isatty())
    st = up.upload()
    s = up.stats
    print(f"delivered {bundle.name}: {len(st.confirmed)} files confirmed; total_bytes={s.bytes_total} "
          f"sent_bytes={s.bytes_sent} resent_bytes={s.bytes_resent} already_on_server={s.bytes_already_on_server} "
          f"checksum_rejections={s.checksum_rejections} retries={s.retries}", flush=True)
    if args.delete_after_confirm:
        n = delete_delivered(bundle, st)
        print(f"deleted {n} delivered file(s) of {bundle.name}", flush=True)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.chunk_mb <= 0 or args.bandwidth_kbps < 0 or args.max_failures < 1 or args.parallel < 1:
        print("rover-upload: error: --chunk-mb, --max-failures and --parallel must be positive, "
              "--bandwidth-kbps not negative",
              file=sys.stderr)
        return 2
    try:
        token = read_token_file(args.token_file)
        if args.pending:
            bundles = pending_bundles(args.bundle)
            if not bundles:
                print(f"nothing to upload in {args.bundle}")
                return 0
            if not asyncio.run(_reachable(args.to)):
                print(f"rover-upload: {args.to} not reachable; {len(bundles)} bundle(s) wait", file=sys.stderr)
                return EX_TEMPFAIL
        else:
            bundles = [args.bundle]
    except RoverError as e:
        print(f"rover-upload: error: {e}", file=sys.stderr)
        return 1
    failed = 0
    for b in bundles:
        try:
            upload_one(b, args, token)
        except RoverError as e:
            # one bad bundle must not hold back the others of a --pending pass
            print(f"rover-upload: error: {e}", file=sys.stderr)
            failed += 1
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
