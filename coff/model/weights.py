"""Weights files: the safetensors tensors and the YAML beside them, tied by a checksum.

Every YAML coff writes beside weights (a run's ``config.yaml``, a shipped ``<name>.yaml``) records
``weights_sha256``, the sha256 of the safetensors file.  Loading checks it, so a damaged file, or a
file paired with another model's YAML, is refused with an error naming both instead of loading and
scoring every box 1.0.  Unreadable files and tensors that do not fit the model are errors too.
"""
from __future__ import annotations

import hashlib
import warnings
from pathlib import Path

import yaml
from torch import Tensor, nn

from coff.data.errors import DataError

CHECKSUM_KEY = "weights_sha256"


def sha256_of(path: str | Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def recorded_checksum(config: Path) -> str | None:
    """The ``weights_sha256`` a weights YAML records (None if it records none)."""
    try:
        doc = yaml.safe_load(Path(config).read_text())
    except yaml.YAMLError as err:
        raise DataError(config, None, f"invalid yaml: {err}") from err
    value = doc.get(CHECKSUM_KEY) if isinstance(doc, dict) else None
    return None if value is None else str(value)


def verify_checksum(weights: Path, config: Path | None) -> None:
    """Refuse ``weights`` when the YAML beside it records another checksum (warn when it records none)."""
    if config is None or not Path(config).is_file():
        return
    expected = recorded_checksum(config)
    if expected is None:
        warnings.warn(f"{config}: no {CHECKSUM_KEY}, so {weights} cannot be verified", stacklevel=3)
        return
    actual = sha256_of(weights)
    if actual != expected:
        raise DataError(config, CHECKSUM_KEY, f"{weights} has sha256 {actual[:16]}..., this yaml expects "
                                              f"{expected[:16]}...: the file is damaged or belongs to other weights")


def read_tensors(weights: str | Path, config: str | Path | None = None, device: str = "cpu") -> dict[str, Tensor]:
    """The tensors of a safetensors file, checked against the checksum of ``config`` when given."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    weights = Path(weights)
    if not weights.is_file():
        raise FileNotFoundError(f"weights not found: {weights}")
    verify_checksum(weights, None if config is None else Path(config))
    try:
        return load_file(str(weights), device=device)
    except (SafetensorError, OSError, ValueError) as err:
        raise DataError(weights, None, f"not a readable safetensors file ({err})") from err


def load_tensors(model: nn.Module, tensors: dict[str, Tensor], source: str | Path) -> None:
    """``model.load_state_dict`` that names the file when the tensors do not fit the model."""
    try:
        model.load_state_dict(tensors)
    except RuntimeError as err:
        first = str(err).strip().splitlines()[1:2] or [str(err)]
        raise DataError(source, "model", f"the weights do not fit the model its yaml describes ({first[0].strip()})") \
            from err
