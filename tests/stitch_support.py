"""Driving the stitcher over a rendered bundle frame by frame, for the stitch tests that look at
its state after each frame (tests/test_stitch_mount.py, tests/test_stitch_weak.py)."""
from contextlib import contextmanager

import numpy as np

from core.config import RoverConfig
from vision.camera_model import CameraModel


def drive(bundle, out, **stitch):
    """Stitch ``bundle`` frame by frame with these StitchConfig values; yields, after each frame,
    (k, stitcher, placement, keyframe index before the frame, whether the frame became the keyframe)."""
    from core.bundle import BundleReader
    from vision.cli import odometry_at
    from vision.stitch import Stitcher
    rd = BundleReader(bundle)
    frames = rd.frames()
    odo = odometry_at(rd.speed(), np.array([f.t_ns for f in frames]))
    cfg = RoverConfig().vision.stitch
    for key, value in stitch.items():
        setattr(cfg, key, value)
    with Stitcher(cfg, CameraModel.load(rd.camera_yaml), out) as st:
        for k, rec in enumerate(frames):
            before = st._ref.index if st._ref is not None else None
            pl = st.add(rec.index, rec.t_ns, rd.read_image(rec), float(odo[k]))
            yield k, st, pl, before, bool(k) and st._ref.index == rec.index != before


@contextmanager
def counted_tracking():
    """vision.stitch's ``track`` watched while in the block: yields the list of the pair counts it
    returned, one per call."""
    import vision.stitch as stitch_mod
    calls: list[int] = []
    real = stitch_mod.track

    def spy(*a, **kw):
        got = real(*a, **kw)
        calls.append(len(got[0]))
        return got
    stitch_mod.track = spy
    try:
        yield calls
    finally:
        stitch_mod.track = real
