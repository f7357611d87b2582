"""The swarm key: 32 secret bytes shared by every unit, kept in a key file.

Key file format: 64 hex characters (optionally followed by a newline), or exactly 32 raw bytes.
``python -m colloc.mavlink.keys generate PATH`` (``colloc key generate``) writes a fresh key
with mode 0600, always (an existing file of another mode is replaced, not rewritten in place).
Loading a key file that its group or others can read warns (:class:`KeyFileWarning`).
"""

from __future__ import annotations

import argparse
import binascii
import os
import secrets
import stat
import sys
import warnings
from pathlib import Path

from colloc.base.errors import ConfigError

KEY_LEN = 32


class KeyFileWarning(UserWarning):
    """A key file readable by its group or by others."""


def key_from_passphrase(passphrase: str) -> bytes:
    """sha256 of a passphrase, as MAVProxy's ``signing setup`` and QGroundControl do."""
    import hashlib

    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def parse_key(data: bytes, source: str = "key") -> bytes:
    """Decode key-file contents (64 hex chars or 32 raw bytes) into 32 bytes."""
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return binascii.unhexlify(text)
        except (binascii.Error, ValueError) as exc:
            raise ConfigError(f"{source}: not a hex key ({exc})") from None
    if len(data) == KEY_LEN:
        return bytes(data)
    raise ConfigError(
        f"{source}: a swarm key is {KEY_LEN} bytes (64 hex characters), got {len(text)} characters"
    )


def load_key(path: str | os.PathLike) -> bytes:
    """Read a 32-byte swarm key from ``path``."""
    path = Path(path)
    try:
        data = path.read_bytes()
        mode = stat.S_IMODE(path.stat().st_mode)
    except OSError as exc:
        raise ConfigError(f"cannot read key file {path}: {exc}") from None
    if mode & 0o077:
        warnings.warn(f"key file {path} is readable by others (mode {mode:04o}): anyone who "
                      f"reads it can sign as any unit; chmod 600 {path}", KeyFileWarning,
                      stacklevel=2)
    return parse_key(data, str(path))


def generate_key(path: str | os.PathLike, overwrite: bool = False) -> bytes:
    """Write a new random key to ``path`` (hex, mode 0600) and return it."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"key file {path} is a directory")
    if path.exists() and not overwrite:
        raise ConfigError(f"{path} exists; refusing to overwrite a swarm key")
    key = secrets.token_bytes(KEY_LEN)
    # a fresh 0600 file renamed over the old one: O_TRUNC would keep an old file's 0644
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        os.fchmod(fd, 0o600)  # whatever the umask
        with os.fdopen(fd, "w") as f:
            f.write(key.hex() + "\n")
        os.replace(tmp, path)
    except OSError:
        # a missing folder: FileNotFoundError, which `colloc key` reports in one line
        tmp.unlink(missing_ok=True)
        raise
    return key


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m colloc.mavlink.keys")
    sub = parser.add_subparsers(dest="cmd", required=True)
    gen = sub.add_parser("generate", help="write a new swarm key file (mode 0600)")
    gen.add_argument("path")
    gen.add_argument("--force", action="store_true", help="overwrite an existing file")
    show = sub.add_parser("fingerprint", help="print a key file's sha256 fingerprint (not the key)")
    show.add_argument("path")
    args = parser.parse_args(argv)
    if args.cmd == "generate":  # errors: colloc.apps.cli prints them in one line
        generate_key(args.path, overwrite=args.force)
        print(f"wrote {args.path} (mode 0600)")
    else:
        import hashlib

        print(hashlib.sha256(load_key(args.path)).hexdigest()[:16])
    return 0


if __name__ == "__main__":
    sys.exit(main())
