"""Inference backends for the detector's dense parts: eager torch, ONNX Runtime or OpenVINO (issue #27).

The dense parts of a :class:`coff.model.detector.CooperativeDetector` (the extractor or backbone after
the pillar scatter, the wire codec's compress / restore, the RPN + anchor head) are exported once per
set of weights and grid to ONNX, cached on disk, and run by ONNX Runtime or OpenVINO on the CPU::

    from coff.model.runtime import accelerate
    det = accelerate(load_detector("fcooper"), backend="auto")
    with torch.no_grad():
        dets = det.decode(det.head(maps))   # the same boxes as eager torch

:func:`accelerate` installs runtime-backed callables on the detector instance; each call still runs
eager torch whenever the runtime cannot stand in for it: in training mode, when a gradient is needed
(grad enabled and an input or a weight requires it), for CUDA tensors, for an input of another shape
or dtype than the exported one, and after the weights were changed in place until the graph has been
rebuilt (which happens on the next call).  ``backend="auto"`` takes the fastest runtime installed,
in the order measured by ``bench/runtime.py`` (:data:`AUTO_ORDER`); a runtime that is missing (or
fails to export / load) falls back to eager torch with one warning.

This module imports neither torch nor a runtime (the command-line parsers use it); the export and
the runners live in :mod:`coff.model.export`.  docs/model.md, "Inference backends".
"""
from __future__ import annotations

import importlib
import os
import warnings
from pathlib import Path

__all__ = ["BACKENDS", "RUNTIMES", "AUTO_ORDER", "accelerate", "add_backend_argument", "backend_of",
           "cache_dir", "check_backend", "default_backend", "resolve_backend", "runtime_available",
           "set_default_backend"]

BACKENDS = ("auto", "torch", "onnxruntime", "openvino")
RUNTIMES = ("onnxruntime", "openvino")  # the exported-graph backends
AUTO_ORDER = ("onnxruntime", "openvino")  # the faster first on the project's CPU (bench/runtime.py, docs/benchmarks.md)

BACKEND_HELP = ("inference backend of the detector's dense parts (extractor, wire codec, RPN + head): auto = the "
                "fastest installed (onnxruntime, then openvino), torch = eager PyTorch; CUDA and training always "
                "run torch, a missing runtime falls back to torch with a warning (docs/model.md)")

# What load_detector accelerates with when it is given no backend: eager torch for library use (training,
# tests); the inference commands (coff detect, eval, node, ...) set their --backend here (coff.cli.main).
_default_backend = "torch"
_warned: set[str] = set()


def check_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`BACKENDS`, else a ValueError naming the choices."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown inference backend {backend!r}; choose from {', '.join(BACKENDS)}")
    return backend


def set_default_backend(backend: str) -> str:
    """Set the backend :func:`coff.model.detector.load_detector` uses when given none; returns the previous one."""
    global _default_backend
    previous, _default_backend = _default_backend, check_backend(backend)
    return previous


def default_backend() -> str:
    """The backend :func:`coff.model.detector.load_detector` uses when given none ("torch" unless set)."""
    return _default_backend


def add_backend_argument(parser, default: str = "auto") -> None:
    """``--backend {auto,torch,onnxruntime,openvino}`` on a command that only infers."""
    parser.add_argument("--backend", choices=BACKENDS, default=default, help=f"{BACKEND_HELP} (default: %(default)s)")


def cache_dir() -> Path:
    """Where exported graphs are kept: ``$COFF_CACHE_DIR/runtime``, by default ``~/.cache/coff/runtime``."""
    root = os.environ.get("COFF_CACHE_DIR")
    if not root:
        root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "coff"
    return Path(root).expanduser() / "runtime"


def runtime_available(name: str) -> Exception | None:
    """None if the runtime ``name`` imports, else the import error."""
    try:
        importlib.import_module(name)
    except Exception as err:  # ImportError, or a broken install (missing shared library, ...)
        return err
    return None


def warn_once(key: str, message: str) -> None:
    """One RuntimeWarning per ``key`` and process."""
    if key not in _warned:
        _warned.add(key)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def resolve_backend(backend: str = "auto", device=None) -> str:
    """The backend that will run: "torch", "onnxruntime" or "openvino".

    ``auto`` is the first of :data:`AUTO_ORDER` that imports; a CUDA ``device`` always gives torch; a
    requested runtime that does not import gives torch with one warning per process.
    """
    check_backend(backend)
    if backend == "torch" or (device is not None and str(device) != "cpu" and not str(device).startswith("cpu")):
        return "torch"
    errors = []
    for name in AUTO_ORDER if backend == "auto" else (backend,):
        err = runtime_available(name)
        if err is None:
            return name
        errors.append(f"{name}: {type(err).__name__}: {err}")
    wanted = "no inference runtime (openvino, onnxruntime) is" if backend == "auto" else f"{backend} is not"
    warn_once(f"missing:{backend}", f"{wanted} installed ({'; '.join(errors)}); the detector runs in eager torch")
    return "torch"


def accelerate(detector, backend: str | None = "auto", cache: str | Path | None = None):
    """Run ``detector``'s dense parts on ``backend`` for inference (None: :func:`default_backend`).

    Returns the same detector, with runtime-backed ``head``, ``backbone.forward`` and (with a codec)
    ``codec.compress`` / ``codec.restore`` installed on the instance; ``backend="torch"`` removes them.
    Graphs are exported lazily, on a part's first eligible call, into ``cache`` (default
    :func:`cache_dir`).
    """
    from coff.model.export import install, uninstall

    backend = check_backend(default_backend() if backend is None else backend)
    uninstall(detector)
    resolved = resolve_backend(backend, detector.device)
    if resolved != "torch":
        install(detector, resolved, Path(cache) if cache is not None else cache_dir(), warn_once)
    return detector


def backend_of(detector) -> str:
    """The backend installed on ``detector`` by :func:`accelerate` ("torch" if none)."""
    accelerator = getattr(detector, "_coff_runtime", None)
    return "torch" if accelerator is None else accelerator.backend
