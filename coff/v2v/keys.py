"""ECDSA P-256 key pairs and the receiver's trust store (a directory of ``<sender_id>.pem``)."""
from __future__ import annotations

from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from coff.data.errors import DataError


def generate_private_key() -> ec.EllipticCurvePrivateKey:
    """A fresh P-256 (secp256r1) private key, the curve of IEEE 1609.2 / ETSI C-ITS."""
    return ec.generate_private_key(ec.SECP256R1())


def save_private_key(key: ec.EllipticCurvePrivateKey, path: str | Path) -> None:
    """Write an unencrypted PKCS#8 PEM, readable by its owner only."""
    path = Path(path)
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.NoEncryption()))
    path.chmod(0o600)


def save_public_key(key: ec.EllipticCurvePublicKey, path: str | Path) -> None:
    """Write a SubjectPublicKeyInfo PEM."""
    Path(path).write_bytes(key.public_bytes(serialization.Encoding.PEM,
                                            serialization.PublicFormat.SubjectPublicKeyInfo))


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


def generate_keys(ids: list[int], out: str | Path) -> dict[int, Path]:
    """Write ``out/<id>.key`` (private) per id and ``out/trust/<id>.pem`` (public); return key paths."""
    out = Path(out)
    trust = out / "trust"
    trust.mkdir(parents=True, exist_ok=True)
    paths = {}
    for cav_id in ids:
        key = generate_private_key()
        paths[int(cav_id)] = out / f"{int(cav_id)}.key"
        save_private_key(key, paths[int(cav_id)])
        save_public_key(key.public_key(), trust / f"{int(cav_id)}.pem")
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
