"""Which torch device a command runs on: the one place that turns ``--device`` into a device."""
from __future__ import annotations

import torch


def resolve_device(device: str | None = "auto") -> str:
    """``auto`` / None -> ``cuda`` when available, else ``cpu``; ``cuda[:N]`` must exist, ``cpu`` always does.

    Raises ValueError naming ``--device`` when the machine has no such device, instead of the
    assertion torch raises deep inside the first ``.to()``.
    """
    if device in (None, "auto"):
        return "cuda" if torch.cuda.is_available() else "cpu"
    name = str(device)
    if name == "cpu":
        return name
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {name}: CUDA is not available on this machine (use cpu or auto)")
        index = int(name.split(":")[1]) if ":" in name and name.split(":")[1].isdigit() else 0
        if index >= torch.cuda.device_count():
            raise ValueError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        return name
    raise ValueError(f"--device {name!r}: expected cpu, cuda, cuda:N or auto")
