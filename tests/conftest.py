"""Suite-wide: BLAS/OpenMP pools on one thread and OpenCV's at most two, before numpy, OpenCV or
onnxruntime start theirs, for this process and every subprocess a test starts.

A CI box may report many more cores than its CPU quota grants; a pool per reported core then
thrashes, and an idle OpenBLAS thread spins after its products (seen on the rover: d141838, the
reason rover.service sets OPENBLAS_NUM_THREADS=1): every timing-sensitive test (heartbeats, the
controller failsafe, frame pacing) starves with it.
"""
from __future__ import annotations

import os

_THREADS = str(max(1, min(2, len(os.sched_getaffinity(0)))))
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402  (after the environment above)

cv2.setNumThreads(int(_THREADS))

import logging  # noqa: E402

import pytest  # noqa: E402
from hypothesis import HealthCheck, settings  # noqa: E402

# properties are checked, not their speed: no per-example deadline and no too-slow health
# check, which a starved CI box fails on time alone (examples and seeds as each test sets them)
settings.register_profile("suite", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("suite")


@pytest.fixture(autouse=True)
def _root_logger_restored():
    """A CLI run in-process installs a stderr handler bound to that test's captured stream;
    left on the root logger, every later test's log lines would hit a closed file."""
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)


# `make test` runs the suite on two xdist workers with --dist loadgroup: each test file stays on
# one worker (its module fixtures, a rendered road or a stitched bundle, are built once), and the
# files that start Ray share one group, so two local Ray clusters never start side by side
_RAY_FILES = {"test_fleet_engine.py", "test_fleet_ingest.py"}


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group("ray" if name in _RAY_FILES else name))
