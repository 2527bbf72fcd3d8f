"""Password and token hashing.

Passwords: scrypt (``hashlib.scrypt``, n=2**14, r=8, p=1, 16-byte random salt) stored as
``scrypt$n$r$p$<salt hex>$<hash hex>``. API tokens: ``ecl_`` + 32 random bytes (url-safe base64), shown
once; only their SHA-256 (a random 256-bit secret needs no salt or stretching) and a short prefix are kept.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets

TOKEN_PREFIX = "ecl_"
SCRYPT_N, SCRYPT_R, SCRYPT_P, SCRYPT_DKLEN = 2**14, 8, 1, 32
MIN_PASSWORD_LENGTH = 10


def hash_password(password: str) -> str:
    """Salted scrypt hash of ``password`` (at least 10 characters)."""
    if len(password) < MIN_PASSWORD_LENGTH:
        raise ValueError(f"password must have at least {MIN_PASSWORD_LENGTH} characters, got {len(password)}")
    salt = os.urandom(16)
    digest = hashlib.scrypt(
        password.encode(), salt=salt, n=SCRYPT_N, r=SCRYPT_R, p=SCRYPT_P, dklen=SCRYPT_DKLEN
    )
    return f"scrypt${SCRYPT_N}${SCRYPT_R}${SCRYPT_P}${salt.hex()}${digest.hex()}"


def verify_password(password: str, stored: str | None) -> bool:
    """True when ``password`` matches the ``stored`` hash (constant-time comparison)."""
    if not stored:
        return False
    try:
        scheme, n, r, p, salt_hex, digest_hex = stored.split("$")
    except ValueError:
        return False
    if scheme != "scrypt":
        return False
    digest = hashlib.scrypt(
        password.encode(),
        salt=bytes.fromhex(salt_hex),
        n=int(n),
        r=int(r),
        p=int(p),
        dklen=len(digest_hex) // 2,
    )
    return hmac.compare_digest(digest.hex(), digest_hex)


def new_token() -> str:
    """A fresh API token (plaintext; show it once, store :func:`hash_token` of it)."""
    return TOKEN_PREFIX + secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    """SHA-256 hex digest of a token, the only form stored."""
    return hashlib.sha256(token.encode()).hexdigest()


def token_display_prefix(token: str) -> str:
    """The first characters of a token, safe to show in lists (``ecl_`` + 8 characters)."""
    return token[: len(TOKEN_PREFIX) + 8]
