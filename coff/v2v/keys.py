"""ECDSA P-256 key pairs and the receiver's trust store (a directory of ``<sender_id>.pem``)."""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from coff.data.errors import DataError


def generate_private_key() -> ec.EllipticCurvePrivateKey:
    """A fresh P-256 (secp256r1) private key, the curve of IEEE 1609.2 / ETSI C-ITS."""
    return ec.generate_private_key(ec.SECP256R1())


def _write_atomic(path: Path, data: bytes, mode: int) -> None:
    """Write ``data`` to ``path`` through a temporary file created with ``mode`` and renamed over it.

    The file never exists with looser permissions than ``mode`` (not even for a moment), and a
    file it replaces stays whole until the new one is complete.
    """
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")  # mode 0600
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def save_private_key(key: ec.EllipticCurvePrivateKey, path: str | Path) -> None:
    """Write an unencrypted PKCS#8 PEM, readable by its owner only (mode 0600 from the start)."""
    _write_atomic(Path(path), key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                serialization.NoEncryption()), 0o600)


def save_public_key(key: ec.EllipticCurvePublicKey, path: str | Path) -> None:
    """Write a SubjectPublicKeyInfo PEM (mode 0644)."""
    _write_atomic(Path(path), key.public_bytes(serialization.Encoding.PEM,
                                               serialization.PublicFormat.SubjectPublicKeyInfo), 0o644)


def load_private_key(path: str | Path) -> ec.EllipticCurvePrivateKey:
    """Read a P-256 private key PEM; DataError names the file when it is not one."""
    try:
        key = serialization.load_pem_private_key(Path(path).read_bytes(), password=None)
    except (ValueError, TypeError) as err:
        raise DataError(path, None, f"not an unencrypted PEM private key ({err})") from None
    if not isinstance(key, ec.EllipticCurvePrivateKey) or not isinstance(key.curve, ec.SECP256R1):
        raise DataError(path, None, "key is not an ECDSA P-256 private key")
    return key


def load_public_key(path: str | Path) -> ec.EllipticCurvePublicKey:
    """Read a P-256 public key PEM."""
    try:
        key = serialization.load_pem_public_key(Path(path).read_bytes())
    except (ValueError, TypeError) as err:
        raise DataError(path, None, f"not a PEM public key ({err})") from None
    if not isinstance(key, ec.EllipticCurvePublicKey) or not isinstance(key.curve, ec.SECP256R1):
        raise DataError(path, None, "key is not an ECDSA P-256 public key")
    return key


def generate_keys(ids: list[int], out: str | Path, overwrite: bool = False) -> dict[int, Path]:
    """Write ``out/<id>.key`` (private) per id and ``out/trust/<id>.pem`` (public); return key paths.

    Every check runs before anything is written: ``out`` (or ``out/trust``) being a file, a negative
    id, and, unless ``overwrite``, any of the keys existing already is a ValueError and leaves the
    folder exactly as it was.  With ``overwrite`` an existing key is replaced.
    """
    out = Path(out)
    trust = out / "trust"
    ids = list(dict.fromkeys(int(i) for i in ids))  # once each, in the order given
    negative = [i for i in ids if i < 0]
    if negative:
        raise ValueError(f"--ids {' '.join(map(str, negative))}: cav ids must be integers >= 0 "
                         f"(the trust store reads <sender_id>.pem)")
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, expected a folder")
    above = next((p for p in out.parents if p.exists()), None)
    if above is not None and not above.is_dir():
        raise ValueError(f"--out {out}: {above} is a file, expected a folder")
    if trust.exists() and not trust.is_dir():
        raise ValueError(f"--out {out}: {trust} is a file, expected a folder (the public keys go there)")
    targets = {i: (out / f"{i}.key", trust / f"{i}.pem") for i in ids}
    existing = [p for pair in targets.values() for p in pair if p.exists() or p.is_symlink()]
    folders = [p for p in existing if p.is_dir()]
    if folders:
        raise ValueError(f"--out {out}: {', '.join(map(str, folders))} is a folder, expected a key file "
                         "(remove it or choose another --out)")
    if existing and not overwrite:
        exist = "1 key exists" if len(existing) == 1 else f"{len(existing)} keys exist"
        raise ValueError(f"--out {out}: {exist} already: {', '.join(map(str, existing))}; "
                         "pass --overwrite to replace them or choose another --out")
    trust.mkdir(parents=True, exist_ok=True)
    paths = {}
    for cav_id, (key_path, pem_path) in targets.items():
        key = generate_private_key()
        save_private_key(key, key_path)
        save_public_key(key.public_key(), pem_path)
        paths[cav_id] = key_path
    return paths


class TrustStore:
    """Public keys of the senders a receiver accepts, by sender id."""

    def __init__(self, keys: dict[int, ec.EllipticCurvePublicKey]):
        self.keys = dict(keys)

    @classmethod
    def from_dir(cls, directory: str | Path) -> "TrustStore":
        """Load every ``<sender_id>.pem`` in ``directory``; other names are a DataError."""
        directory = Path(directory)
        if not directory.is_dir():
            raise DataError(directory, None, "trust store directory does not exist")
        keys = {}
        for pem in sorted(directory.glob("*.pem")):
            if not pem.stem.isdigit():
                raise DataError(pem, None, "trust store files must be named <sender_id>.pem")
            keys[int(pem.stem)] = load_public_key(pem)
        return cls(keys)

    def get(self, sender_id: int) -> ec.EllipticCurvePublicKey | None:
        return self.keys.get(sender_id)

    def __contains__(self, sender_id: int) -> bool:
        return sender_id in self.keys

    def __len__(self) -> int:
        return len(self.keys)
