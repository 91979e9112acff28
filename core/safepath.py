"""Files inside a bundle, opened without ever following a symbolic link.

A bundle is a folder of regular files. A link inside it (``frames/passwd.jpg -> /etc/passwd``,
or a linked ``frames/`` folder) would make the tools hash, deliver or delete something outside
the bundle, so every component of a bundle-relative path is opened with ``O_NOFOLLOW``
relative to its parent's descriptor: a link anywhere on the way is a
:class:`~core.errors.BundleError` naming the path, and nothing outside is touched.
"""
from __future__ import annotations

import errno
import hashlib
import os
import stat
from contextlib import contextmanager
from pathlib import Path, PurePosixPath
from typing import BinaryIO, Iterator

from core.errors import BundleError

_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0)


def check_inside(rel: str, what: str = "path") -> str:
    """A relative '/'-separated path that stays inside its folder (no '..', no absolute)."""
    if not isinstance(rel, str) or not rel or "\x00" in rel or "\\" in rel or "\n" in rel:
        raise BundleError(f"bad {what} {str(rel)[:80]!r}: empty or with NUL, backslash or newline")
    p = PurePosixPath(rel)
    if p.is_absolute() or any(part in ("..", "") for part in rel.split("/")):
        raise BundleError(f"bad {what} {rel[:80]!r}: must stay inside the bundle (relative, no '..')")
    return rel


def _refuse(root: Path, rel: str, e: OSError) -> BundleError:
    if e.errno in (errno.ELOOP, errno.ENOTDIR, errno.EMLINK):
        return BundleError(f"{root / rel}: a symbolic link (or not a folder) on the way; "
                           "a bundle holds regular files only")
    return BundleError(f"{root / rel}: {e.strerror or e}")


@contextmanager
def _parent_fd(root: Path, rel: str) -> Iterator[tuple[int, str]]:
    """Descriptor of the folder holding ``rel`` (every step without following links) and the last name."""
    check_inside(rel)
    parts = rel.split("/")
    try:
        fd = os.open(root, os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_CLOEXEC", 0))
    except OSError as e:
        raise BundleError(f"{root}: cannot open the bundle folder: {e.strerror or e}") from e
    try:
        for i, part in enumerate(parts[:-1]):
            try:
                nxt = os.open(part, _DIR_FLAGS, dir_fd=fd)
            except FileNotFoundError:
                raise
            except OSError as e:
                raise _refuse(root, "/".join(parts[:i + 1]), e) from e
            os.close(fd)
            fd = nxt
        yield fd, parts[-1]
    finally:
        os.close(fd)


def open_in(root: str | Path, rel: str) -> BinaryIO:
    """``root/rel`` opened for reading; BundleError when a link or not a regular file."""
    root = Path(root)
    with _parent_fd(root, rel) as (dfd, name):
        try:
            # O_NONBLOCK: a FIFO planted in a bundle must not hang the reader (refused below)
            fd = os.open(name, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0), dir_fd=dfd)
        except FileNotFoundError:
            raise
        except OSError as e:
            raise _refuse(root, rel, e) from e
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise BundleError(f"{root / rel}: not a regular file")
    return os.fdopen(fd, "rb")


def size_in(root: str | Path, rel: str) -> int:
    with open_in(root, rel) as fh:
        return os.fstat(fh.fileno()).st_size


def read_in(root: str | Path, rel: str) -> bytes:
    with open_in(root, rel) as fh:
        return fh.read()


def sha256_in(root: str | Path, rel: str) -> str:
    h = hashlib.sha256()
    with open_in(root, rel) as fh:
        while b := fh.read(1 << 20):
            h.update(b)
    return h.hexdigest()


def unlink_in(root: str | Path, rel: str) -> bool:
    """Remove the regular file ``root/rel``; False when absent. Never reaches through a link."""
    root = Path(root)
    try:
        with _parent_fd(root, rel) as (dfd, name):
            st = os.stat(name, dir_fd=dfd, follow_symlinks=False)
            if not stat.S_ISREG(st.st_mode):
                raise BundleError(f"{root / rel}: not a regular file; not deleted")
            os.unlink(name, dir_fd=dfd)
            return True
    except FileNotFoundError:
        return False


def links_under(root: str | Path) -> list[Path]:
    """Every symbolic link inside ``root`` (files and folders; links are not followed)."""
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath, name)
            if p.is_symlink():
                out.append(p)
    return sorted(out)
