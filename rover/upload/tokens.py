"""Per-vehicle bearer tokens of the ingest server.

The tokens file has one line per vehicle, ``VEHICLE_ID TOKEN`` or
``VEHICLE_ID sha256:<hex>`` (blank lines and ``#`` comments allowed). Only sha256
digests are kept in memory, and every presented token is compared against every
stored digest in constant time, so neither timing nor a memory dump gives a token away.
"""
from __future__ import annotations

import hashlib
import hmac
import re
from pathlib import Path

from core.configschema import read_text_file
from core.errors import ConfigError

_VEHICLE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
_HEX = re.compile(r"^[0-9a-fA-F]{64}$")
MIN_TOKEN_CHARS = 16


def token_digest(token: str) -> bytes:
    return hashlib.sha256(token.encode("utf-8")).digest()


class TokenStore:
    """Maps a presented bearer token to its vehicle id, or None."""

    def __init__(self, digests: dict[str, bytes]):
        if not digests:
            raise ConfigError("no vehicle tokens configured")
        self._digests = dict(digests)

    @classmethod
    def load(cls, path: str | Path) -> "TokenStore":
        p = Path(path)
        text = read_text_file(p, "tokens file")
        digests: dict[str, bytes] = {}
        for lineno, raw in enumerate(text.splitlines(), start=1):
            line = raw.strip()
            if not line or line.startswith("#"):
                continue
            fields = line.split()
            if len(fields) != 2:
                raise ConfigError(f"{p}:{lineno}: expected 'VEHICLE_ID TOKEN' or 'VEHICLE_ID sha256:<hex>'")
            vehicle, secret = fields
            if not _VEHICLE.fullmatch(vehicle):
                raise ConfigError(f"{p}:{lineno}: bad vehicle id {vehicle[:40]!r}")
            if vehicle in digests:
                raise ConfigError(f"{p}:{lineno}: vehicle {vehicle!r} listed twice")
            if secret.startswith("sha256:"):
                hexpart = secret[len("sha256:"):]
                if not _HEX.fullmatch(hexpart):
                    raise ConfigError(f"{p}:{lineno}: sha256: must be followed by 64 hex digits")
                digests[vehicle] = bytes.fromhex(hexpart)
            else:
                if len(secret) < MIN_TOKEN_CHARS:
                    raise ConfigError(f"{p}:{lineno}: token of {vehicle!r} is shorter than {MIN_TOKEN_CHARS} characters")
                digests[vehicle] = token_digest(secret)
        if not digests:
            raise ConfigError(f"{p}: no vehicle tokens in the file")
        return cls(digests)

    @property
    def vehicles(self) -> list[str]:
        return sorted(self._digests)

    def vehicle_for(self, token: str | None) -> str | None:
        """The vehicle owning ``token``; None when missing or wrong."""
        if not token:
            return None
        presented = token_digest(token)
        found = None
        for vehicle, digest in self._digests.items():
            # no early exit: the time spent does not depend on which entry matched
            if hmac.compare_digest(presented, digest):
                found = vehicle
        return found

    def vehicle_for_header(self, authorization: str | None) -> str | None:
        """The vehicle of an ``Authorization: Bearer <token>`` header value."""
        if not authorization:
            return None
        scheme, _, token = authorization.strip().partition(" ")
        if scheme.lower() != "bearer":
            return None
        return self.vehicle_for(token.strip())


def read_token_file(path: str | Path) -> str:
    """The client's token file: the token alone (surrounding whitespace ignored)."""
    p = Path(path)
    try:
        token = p.read_text(encoding="utf-8").strip()
    except OSError as e:
        raise ConfigError(f"{p}: cannot read token file: {e.strerror or e}") from e
    except UnicodeDecodeError as e:
        raise ConfigError(f"{p}: token file is not UTF-8 text") from e
    if not token or any(c.isspace() for c in token):
        raise ConfigError(f"{p}: token file must hold the token alone, one word")
    return token
