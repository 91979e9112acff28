"""The vehicle-side bundle pieces of an upload: the manifest's file table checked against the
files, and, once the server has confirmed them, deleting the delivered files."""
from __future__ import annotations

import json
import os
from pathlib import Path

from core.bundle import MANIFEST
from core.errors import BundleError, UploadError
from core.safepath import read_in, size_in, unlink_in
from rover.upload.state import UploadState
from rover.upload.tus import check_relative_path


def manifest_files(bundle: Path) -> tuple[bytes, dict[str, dict]]:
    """Raw manifest and its file table; each listed file must exist with its listed size."""
    p = bundle / MANIFEST
    try:
        raw = read_in(bundle, MANIFEST)
        files = json.loads(raw)["files"]
    except FileNotFoundError as e:
        raise BundleError(f"{p}: missing; a bundle is uploaded only after the run closed it "
                          "(or `rover bundle repair`)") from e
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise BundleError(f"{p}: unreadable manifest: {e}") from e
    if not isinstance(files, dict):
        raise BundleError(f"{p}: 'files' is not a table")
    for rel, entry in files.items():
        try:
            check_relative_path(rel)
        except ValueError as e:
            raise BundleError(f"{p}: {e}") from e
        if not isinstance(entry, dict):
            raise BundleError(f"{p}: entry for {rel} is not a table")
        f = bundle / rel
        try:
            size = size_in(bundle, rel)        # a link on the way is refused, never followed
        except FileNotFoundError as e:
            raise BundleError(f"{f}: listed in the manifest but missing") from e
        except OSError as e:
            raise BundleError(f"{f}: unreadable: {e.strerror or e}") from e
        if size != entry.get("bytes"):
            raise BundleError(f"{f}: {size} bytes, the manifest says {entry.get('bytes')}")
    return raw, files


def delete_delivered(bundle: Path, st: UploadState) -> int:
    """Delete the content files the server confirmed, keeping manifest.json and upload.json as a receipt."""
    if not st.delivered:
        raise UploadError(f"{bundle}: not confirmed as delivered; nothing deleted")
    n = 0
    for rel in st.confirmed:
        check_relative_path(rel)
        # through a linked folder, rel would name a file outside the bundle: unlink_in refuses
        if unlink_in(bundle, rel):
            n += 1
    for dirpath, dirnames, filenames in os.walk(bundle, topdown=False):
        if Path(dirpath) != bundle and not os.path.islink(dirpath) and not os.listdir(dirpath):
            os.rmdir(dirpath)
    return n
