"""Bearer tokens with roles (viewer < operator < admin).

A token is ``rgl_<key_id>_<secret>``: ``key_id`` (public, 12 hex) finds the row, ``secret`` (32
random bytes, urlsafe base64) is checked against a salted scrypt hash. Nothing else about the
token is stored, and it is shown once, when it is created (``regula token create``). There are
no default credentials: without a token row nobody gets in.

scrypt is deliberately slow (~tens of ms); a verified token is remembered in this process for
``CACHE_TTL_S`` under a keyed digest (never the token itself), so steady API traffic does not pay
the KDF on every request. A revoked token stops working within that TTL in other processes, at
once in the process that revoked it.
"""

from __future__ import annotations

import hashlib
import hmac
import math
import secrets
import threading
import time
from dataclasses import dataclass
from datetime import datetime

from service.store import queries
from service.store.auth_models import ApiToken

ROLES = ("viewer", "operator", "admin")
ROLE_RANK = {r: i for i, r in enumerate(ROLES)}
PREFIX = "rgl"
SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**14, 8, 1
SCHEME = f"scrypt${SCRYPT_N}${SCRYPT_R}${SCRYPT_P}"
CACHE_TTL_S = 60.0


class TokenError(ValueError):
    """A token request that cannot be carried out (bad role, name taken, unknown name)."""


@dataclass(frozen=True)
class Principal:
    """Who is calling: the token's name and role."""

    name: str
    role: str
    token_id: int

    @property
    def actor(self) -> str:
        """How the caller appears in the audit log."""
        return f"token:{self.name}"

    def has(self, role: str) -> bool:
        return ROLE_RANK[self.role] >= ROLE_RANK[role]


def _kdf(secret: str, salt: bytes, scheme: str) -> bytes:
    kind, n, r, p = scheme.split("$")
    if kind != "scrypt":
        raise TokenError(f"unknown token hash scheme {kind!r}")
    return hashlib.scrypt(secret.encode(), salt=salt, n=int(n), r=int(r), p=int(p), maxmem=64 * 1024 * 1024, dklen=32)


def parse_token(token: str) -> tuple[str, str] | None:
    parts = token.split("_", 2)
    if len(parts) != 3 or parts[0] != PREFIX or not parts[1] or not parts[2] or len(token) > 200:
        return None
    return parts[1], parts[2]


def create_token(store, name: str, role: str, *, created_by: str = "cli") -> tuple[str, ApiToken]:
    """A new token (returned once, in clear) and its row (salted hash only)."""
    if role not in ROLES:
        raise TokenError(f"unknown role {role!r}; one of {', '.join(ROLES)}")
    name = name.strip()
    if not name or len(name) > 200:
        raise TokenError("a token name must be 1 to 200 characters")
    key_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    salt = secrets.token_bytes(16)
    now = datetime.utcnow()
    row = ApiToken(key_id=key_id, name=name, role=role, hash_scheme=SCHEME, salt_hex=salt.hex(),
                   hash_hex=_kdf(secret, salt, SCHEME).hex(), created_at=now, created_by=created_by)
    if queries.insert_token(store, row, created_by, now) is None:
        raise TokenError(f"a token named {name!r} exists already (revoke it or choose another name)")
    return f"{PREFIX}_{key_id}_{secret}", row


def revoke_token(store, name: str, *, actor: str = "cli") -> ApiToken:
    row = queries.revoke_token(store, name, actor, datetime.utcnow())
    if row is None:
        raise TokenError(f"no token named {name!r}")
    return row


def list_tokens(store) -> list[ApiToken]:
    return queries.list_tokens(store)


class TokenVerifier:
    """Checks bearer tokens against the store, with a short in-process cache of verified ones.

    The KDF (scrypt, tens of ms of CPU) runs once per token and process, and once at a time: when
    a cached entry expires (every ``ttl_s``, to notice a revocation made elsewhere, e.g. by the CLI)
    the token is revalidated by its row alone - not revoked, same role, same stored hash as when its
    secret was proven - and concurrent first requests with one new token wait for one KDF run.
    Before, every request in flight at an expiry ran its own scrypt: at 200 requests/s that stalled
    the API for about a second once a minute (POST /api/v1/overrides p99 1.1 s on 2 idle cores)."""

    def __init__(self, store, ttl_s: float = CACHE_TTL_S):
        self.store = store
        self.ttl_s = ttl_s
        self._key = secrets.token_bytes(32)  # the cache never holds a token, only an HMAC of it
        self._cache: dict[bytes, tuple[Principal, float]] = {}
        self._rejected: dict[bytes, float] = {}
        # digest -> (token id, the row's hash) of tokens whose secret passed the KDF in this process
        self._proven: dict[bytes, tuple[int, str]] = {}
        self._kdf_locks: dict[bytes, threading.Lock] = {}
        self._touched: dict[int, float] = {}  # token id -> when its last_used_at was last written
        self._lock = threading.Lock()

    def _digest(self, token: str) -> bytes:
        return hmac.new(self._key, token.encode(), hashlib.sha256).digest()

    def forget(self, token_id: int | None = None) -> None:
        with self._lock:
            if token_id is None:
                self._cache.clear()
                self._proven.clear()
            else:
                self._cache = {k: v for k, v in self._cache.items() if v[0].token_id != token_id}
                self._proven = {k: v for k, v in self._proven.items() if v[0] != token_id}

    def cached(self, token: str) -> Principal | None:
        """The principal of a recently verified token, without touching the store or the KDF."""
        hit = self._cache.get(self._digest(token))
        if hit is not None and hit[1] > time.monotonic():
            return hit[0]
        return None

    def _fresh(self, d: bytes, now: float) -> tuple[bool, Principal | None]:
        """(decided, principal) from the caches alone: a live entry, or a recent rejection."""
        with self._lock:
            hit = self._cache.get(d)
            bad = self._rejected.get(d)
        if hit is not None and hit[1] > now:
            return True, hit[0]
        if bad is not None and bad > now:  # a wrong secret does not buy another KDF run for a while
            return True, None
        return False, None

    def verify(self, token: str) -> Principal | None:
        parsed = parse_token(token)
        if parsed is None:
            return None
        d = self._digest(token)
        decided, who = self._fresh(d, time.monotonic())
        if decided:
            return who
        key_id, secret = parsed
        row = queries.token_by_key_id(self.store, key_id)
        if row is None or row.revoked_at is not None:
            return None
        with self._lock:
            proven = self._proven.get(d)
        if proven == (row.id, row.hash_hex) and row.role in ROLES:  # its secret passed the KDF here already
            return self._admit(d, Principal(row.name, row.role, row.id))
        with self._lock:
            kdf_lock = self._kdf_locks.setdefault(d, threading.Lock())
        with kdf_lock:  # one KDF run per token at a time; the others find its outcome cached
            decided, who = self._fresh(d, time.monotonic())
            if decided:
                return who
            try:
                ok = hmac.compare_digest(_kdf(secret, bytes.fromhex(row.salt_hex), row.hash_scheme).hex(),
                                         row.hash_hex)
            except (TokenError, ValueError):
                ok = False
            now = time.monotonic()
            with self._lock:
                self._kdf_locks.pop(d, None)
                if not ok or row.role not in ROLES:
                    if len(self._rejected) > 10_000:
                        self._rejected.clear()
                    self._rejected[d] = now + self.ttl_s
                    return None
                if len(self._proven) > 10_000:
                    self._proven.clear()
                self._proven[d] = (row.id, row.hash_hex)
            return self._admit(d, Principal(row.name, row.role, row.id))

    def _admit(self, d: bytes, principal: Principal) -> Principal:
        """Cache a verified principal for ``ttl_s`` and note when its token was last verified."""
        now = time.monotonic()
        with self._lock:  # the requests revalidating one token at an expiry write its row once
            due = self._touched.get(principal.token_id, -math.inf) <= now - self.ttl_s
            if due:
                self._touched[principal.token_id] = now
        if due:
            try:  # best effort: when the token was last verified (at most once per cache TTL)
                queries.touch_token(self.store, principal.token_id, datetime.utcnow())
            except Exception:  # noqa: BLE001 - bookkeeping only
                pass
        with self._lock:
            if len(self._cache) > 10_000:
                self._cache.clear()
            self._cache[d] = (principal, now + self.ttl_s)
        return principal
