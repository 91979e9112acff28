"""Removing a committed bundle's uploads: a stop cancels the removals not yet begun, and start-up
finishes them from the note each one leaves first, so a stop is prompt and a crash loses nothing
(a 36 000-file bundle's removal took minutes on a busy disk and held up SIGTERM)."""
from __future__ import annotations

import threading
import time
from pathlib import Path

from rover.upload.partial import FORGET_PREFIX, PartialStore


def _store(data: Path) -> PartialStore:
    return PartialStore(data, expire_s=3600, max_upload_bytes=1 << 20, max_bundle_bytes=1 << 30)


def _uploads(store: PartialStore, n: int, bundle: str = "20261215T010000Z_rover01") -> list:
    return [store.create("rover01", bundle, f"frames/{i:06d}.jpg", 10) for i in range(n)]


def test_a_stop_cancels_queued_removals_and_start_up_finishes_them(tmp_path):
    store = _store(tmp_path)
    gone, kept = _uploads(store, 5), _uploads(store, 2, "20261215T020000Z_rover01")
    started = threading.Event()

    def hold_until_stopping() -> None:      # the removal thread is busy when the stop comes
        started.set()
        while not store._remover._shutdown:
            time.sleep(0.01)

    store._remover.submit(hold_until_stopping)
    started.wait(10)
    store.delete_many_later(gone)
    assert not any(u.id in store.uploads for u in gone)         # forgotten at once
    store.close()                                                # returns: the queued removal is cancelled
    assert all((store.root / u.id).is_dir() for u in gone)
    assert len(list(store.root.glob(FORGET_PREFIX + "*"))) == 1

    with _store(tmp_path) as again:
        assert set(again.uploads) == {u.id for u in kept}
        assert not any((again.root / u.id).exists() for u in gone)
        assert all((again.root / u.id / "data").is_file() for u in kept)
        assert not list(again.root.glob(FORGET_PREFIX + "*"))


def test_a_removal_that_runs_leaves_neither_folders_nor_note(tmp_path):
    with _store(tmp_path) as store:
        gone = _uploads(store, 3)
        store.delete_many_later(gone)
    assert sorted(p.name for p in store.root.iterdir()) == []


def test_a_note_never_reaches_outside_the_upload_root(tmp_path):
    store = _store(tmp_path)
    keep = _uploads(store, 1)[0]
    store.close()
    outside = tmp_path / "victim"
    outside.mkdir()
    (outside / "info.json").write_text("{}")
    (store.root / f"{FORGET_PREFIX}x").write_text(f"../victim\n\n.\n..\n{outside}\nnot-an-upload")
    with _store(tmp_path) as again:
        assert set(again.uploads) == {keep.id}
    assert (outside / "info.json").is_file()
