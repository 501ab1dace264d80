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
rebuilt (which happens on the next call).  ``backend="auto"`` times each part on every installed
runtime of :data:`AUTO_ORDER` and on torch on its first call, and keeps a runtime only where it is
clearly faster on this CPU (the choice is cached beside the graphs); ``precision="bf16"`` runs
OpenVINO in bfloat16 where the CPU has it, and ``precision="int8"`` quantises the extractor and the RPN + head
(their first inputs calibrate them).  A runtime that is missing (or fails to export / load)
falls back to eager torch with one warning.

This module imports neither torch nor a runtime (the command-line parsers use it); the export and
the runners live in :mod:`coff.model.export`.  docs/model.md, "Inference backends".
"""
from __future__ import annotations

import functools
import importlib
import os
import warnings
from pathlib import Path

from coff.model.memory import keep_freed_memory

__all__ = ["BACKENDS", "RUNTIMES", "AUTO_ORDER", "PRECISIONS", "accelerate", "add_backend_argument", "backend_of",
           "bf16_supported", "cache_dir", "check_backend", "check_precision", "default_backend", "default_precision",
           "keep_freed_memory", "precision_of", "resolve_backend", "resolve_precision", "runtime_available",
           "set_default_backend", "set_default_precision"]

BACKENDS = ("auto", "torch", "onnxruntime", "openvino")
RUNTIMES = ("onnxruntime", "openvino")  # the exported-graph backends
# The candidates of "auto", each part timed on this CPU on its first call (coff.model.export.Accelerator.choose)
AUTO_ORDER = ("onnxruntime", "openvino")
PRECISIONS = ("fp32", "bf16", "int8")

BACKEND_HELP = ("inference backend of the detector's dense parts (extractor, wire codec, RPN + head): auto = per "
                "part, an installed runtime where it is 1.2x faster than torch on this CPU (timed once, cached), "
                "else torch; torch = eager PyTorch; "
                "CUDA and training always run torch, a missing runtime falls back to torch with a warning "
                "(docs/model.md)")
PRECISION_HELP = ("arithmetic of the exported graphs: fp32 agrees with torch to 1e-4; bf16 runs OpenVINO in bfloat16 "
                  "where the CPU has it (AVX512-BF16, AMX: the RPN + head about 1.8x faster, head maps within 0.05 "
                  "of fp32, held-out AP within 0.13 point), else fp32 with a warning; int8 quantises the extractor and the RPN + head on "
                  "either runtime, each calibrated on its first 8 inputs (which run in eager torch): 2-3x faster "
                  "than torch, held-out AP within 0.25-0.6 point (for a vehicle; compare methods in fp32)")

# What load_detector accelerates with when it is given no backend: eager torch for library use (training,
# tests); the inference commands (coff detect, eval, node, ...) set their --backend here (coff.cli.main).
_default_backend = "torch"
_default_precision = "fp32"
_warned: set[str] = set()


def _one_of(value: str, choices: tuple[str, ...], what: str) -> str:
    if value not in choices:
        raise ValueError(f"unknown inference {what} {value!r}; choose from {', '.join(choices)}")
    return value


def check_backend(backend: str) -> str:
    """``backend`` if it is one of :data:`BACKENDS`, else a ValueError naming the choices."""
    return _one_of(backend, BACKENDS, "backend")


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else a ValueError naming the choices."""
    return _one_of(precision, PRECISIONS, "precision")


def set_default_backend(backend: str) -> str:
    """Set the backend :func:`coff.model.detector.load_detector` uses when given none; returns the previous one."""
    global _default_backend
    previous, _default_backend = _default_backend, check_backend(backend)
    return previous


def set_default_precision(precision: str) -> str:
    """Set the precision :func:`accelerate` uses when given none; returns the previous one."""
    global _default_precision
    previous, _default_precision = _default_precision, check_precision(precision)
    return previous


def default_backend() -> str:
    """The backend :func:`coff.model.detector.load_detector` uses when given none ("torch" unless set)."""
    return _default_backend


def default_precision() -> str:
    """The precision :func:`accelerate` uses when given none ("fp32" unless set)."""
    return _default_precision


def add_backend_argument(parser, default: str = "auto") -> None:
    """``--backend {auto,torch,onnxruntime,openvino}`` and ``--precision {fp32,bf16,int8}`` on a command that only infers."""
    parser.add_argument("--backend", choices=BACKENDS, default=default, help=f"{BACKEND_HELP} (default: %(default)s)")
    parser.add_argument("--precision", choices=PRECISIONS, default="fp32",
                        help=f"{PRECISION_HELP} (default: %(default)s)")


@functools.cache
def bf16_supported() -> bool:
    """Whether OpenVINO imports and reports native bfloat16 on this CPU (asked once per process)."""
    if runtime_available("openvino") is not None:
        return False
    import openvino

    try:
        return "BF16" in openvino.Core().get_property("CPU", "OPTIMIZATION_CAPABILITIES")
    except Exception:  # a CPU plugin that cannot start
        return False


def resolve_precision(backend: str, precision: str) -> str:
    """The precision that will run on the resolved ``backend``: bf16 needs OpenVINO on a CPU that has it, int8 a
    runtime; eager torch runs fp32."""
    check_precision(precision)
    if precision == "fp32" or backend == "torch":
        return "fp32"
    if precision == "int8":  # both runtimes read the quantised graph; VNNI or AMX makes it fast
        if runtime_available("onnxruntime") is not None:  # whose static quantiser makes the graph
            warn_once("int8", "int8 needs onnxruntime's quantiser, which is not installed; the dense parts run in fp32")
            return "fp32"
        return "int8"
    if backend == "onnxruntime":
        raise ValueError("--precision bf16 runs on openvino (or auto); onnxruntime runs fp32 only")
    if not bf16_supported():
        warn_once("bf16", "this CPU (or OpenVINO) has no native bfloat16; the dense parts run in fp32")
        return "fp32"
    return "bf16"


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

    ``auto`` stays "auto" (each part timed on both runtimes) when both of :data:`AUTO_ORDER` import, and
    is the one that imports otherwise; a CUDA ``device`` always gives torch; a requested runtime that
    does not import gives torch with one warning per process.
    """
    check_backend(backend)
    if backend == "torch" or (device is not None and str(device) != "cpu" and not str(device).startswith("cpu")):
        return "torch"
    errors, found = [], []
    for name in AUTO_ORDER if backend == "auto" else (backend,):
        err = runtime_available(name)
        if err is None:
            found.append(name)
        else:
            errors.append(f"{name}: {type(err).__name__}: {err}")
    if found:
        return found[0] if len(found) == 1 else "auto"
    wanted = "no inference runtime (openvino, onnxruntime) is" if backend == "auto" else f"{backend} is not"
    warn_once(f"missing:{backend}", f"{wanted} installed ({'; '.join(errors)}); the detector runs in eager torch")
    return "torch"


def accelerate(detector, backend: str | None = "auto", cache: str | Path | None = None, precision: str | None = None):
    """Run ``detector``'s dense parts on ``backend`` for inference (None: :func:`default_backend`).

    Returns the same detector, with runtime-backed ``head``, ``backbone.forward`` and (with a codec)
    ``codec.compress`` / ``codec.restore`` installed on the instance; ``backend="torch"`` removes them.
    Graphs are exported lazily, on a part's first eligible call, into ``cache`` (default
    :func:`cache_dir`).  ``precision`` (None: :func:`default_precision`) is "fp32", "bf16" or "int8"
    (:func:`resolve_precision`).
    """
    from coff.model.export import install, uninstall

    backend = check_backend(default_backend() if backend is None else backend)
    precision = check_precision(default_precision() if precision is None else precision)
    uninstall(detector)
    resolved = resolve_backend(backend, detector.device)
    if resolved != "torch":
        install(detector, resolved, Path(cache) if cache is not None else cache_dir(), warn_once,
                resolve_precision(resolved, precision))
    return detector


def precision_of(detector) -> str:
    """The precision of the graphs installed on ``detector`` by :func:`accelerate` ("fp32" if none)."""
    accelerator = getattr(detector, "_coff_runtime", None)
    return "fp32" if accelerator is None else accelerator.precision


def backend_of(detector) -> str:
    """The backend installed on ``detector`` by :func:`accelerate` ("torch" if none).

    With "auto", the runtimes its parts chose so far: "auto" before the first call, then for example
    "openvino" or "auto (extractor: onnxruntime, head: openvino)"; " bf16" or " int8" is appended.
    """
    accelerator = getattr(detector, "_coff_runtime", None)
    return "torch" if accelerator is None else accelerator.describe()
