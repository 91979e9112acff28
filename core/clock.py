"""UTC wall-clock time as the bundle files write it (manifests, session logs, simulator bundles)."""
from __future__ import annotations

import datetime as dt


def utc_now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def utc_iso(t: dt.datetime) -> str:
    """ISO 8601 with milliseconds and a Z: 2026-12-25T09:00:00.000Z."""
    return t.strftime("%Y-%m-%dT%H:%M:%S.%f")[:-3] + "Z"
