"""Export a detector's dense parts to ONNX, cache them, and run them with ONNX Runtime or OpenVINO.

The public entry point is :func:`coff.model.runtime.accelerate`; this module holds the machinery.

Parts (each a fixed-shape graph, the grid's, with a dynamic batch axis):

* ``extractor``: ``detector.backbone(pseudo_image, occupied)``, everything after the pillar scatter,
  occupancy mask included: (B, C_pfn, ny, nx) float32 + (B, ny, nx) bool -> (B, C, H, W);
* ``compress`` / ``restore``: the wire codec (``ModelConfig.wire_channels``), (B, C, H, W) <-> (B, c, H, W);
* ``head``: ``detector.head(fused)``, the RPN (split "extractor") and the anchor head:
  (B, C, H, W) -> cls, reg, dir.

The cache key of a graph hashes the part, the model config (grid included), the values of every
tensor the graph bakes in (weights and BatchNorm statistics), the input shapes, torch's and the
runtime's versions and the opset; the file name also carries ``detector.model_id``.  So a graph is
reused by every process that loads the same weights on the same grid, and a changed weight file, a
changed grid or weights changed in place (training, ``load_state_dict``) give a new export.
"""
from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import platform
import time
import tempfile
import threading
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn

from coff.model.head import HeadOutput
from coff.model.memory import malloc_tuned

log = logging.getLogger(__name__)

FORMAT = 1  # bump when what is exported changes
OPSET = 17


def runtime_version(backend: str) -> str:
    if backend == "onnxruntime":
        import onnxruntime
        return onnxruntime.__version__
    if backend == "openvino":
        import openvino
        return openvino.get_version()
    raise ValueError(f"not a runtime: {backend!r}")


# ---------------------------------------------------------------------------------------------- parts
class _Graph(nn.Module):
    """What gets traced: the class implementation of a part (never the installed runtime callables)."""

    def __init__(self, fn: Callable, *modules: nn.Module):
        super().__init__()
        self.fn = fn
        self.parts = nn.ModuleList(m for m in modules if m is not None)

    def forward(self, *inputs):
        return self.fn(*inputs)


@dataclass
class Part:
    """One exported part of a detector and its runner."""

    name: str
    modules: tuple[nn.Module, ...]  # whose tensors the graph bakes in
    reference: Callable  # the eager torch implementation
    inputs: tuple[tuple[tuple[int, ...], torch.dtype], ...]  # per input: shape without the batch, dtype
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    runner: object = None
    fingerprint: tuple = ()
    threads: int = 0
    failed: bool = False
    path: Path | None = None
    backend: str | None = None  # the runtime that runs it ("auto" chooses per part)
    calibration: list = field(default_factory=list)  # int8: its first inputs (per call, the arrays of one row)
    calibrated: str = ""  # int8: the hash of the calibration its graph was quantised on ("" while collecting)

    def tensors(self) -> list[Tensor]:
        return [t for m in self.modules for t in (*m.parameters(), *m.buffers())]

    def current_fingerprint(self) -> tuple:
        # _version counts in-place writes (optimiser steps, load_state_dict, BatchNorm statistics)
        return tuple((id(t), t.data_ptr(), _version(t)) for t in self.tensors())

    def fresh(self, threads: int) -> bool:
        """Whether the runner was built for the current weights and thread count."""
        return self.runner is not None and self.threads == threads and self.fingerprint == self.current_fingerprint()


def _version(t: Tensor) -> int:
    try:
        return t._version
    except RuntimeError:  # an inference tensor (made under torch.inference_mode) has no version counter
        return -1


def _head_maps(det_cls, detector) -> Callable:
    def maps(fused: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        out = det_cls.head(detector, fused)
        return out.cls, out.reg, out.dir
    return maps


def _parts(detector) -> dict[str, Part]:
    cfg = detector.cfg
    grid = cfg.grid
    ny, nx = grid.ny, grid.nx
    H, W = grid.map_shape
    C = detector.map_channels
    det_cls = type(detector)
    head_modules = tuple(m for m in (detector.rpn, detector.anchor_head) if m is not None)
    backbone = detector.backbone
    parts = {
        # The pseudo-image enters in the pillar scatter's own layout, (B, ny, nx, C): no copy to NCHW.
        "extractor": Part("extractor", (backbone,),
                          lambda p, o: type(backbone).forward(backbone, p.permute(0, 3, 1, 2), o),
                          (((ny, nx, detector.encoder.out_channels), torch.float32), ((ny, nx), torch.bool)),
                          ("pseudo_image_nhwc", "occupied"), ("map",)),
        "head": Part("head", head_modules, _head_maps(det_cls, detector),
                     (((C, H, W), torch.float32),), ("fused",), ("cls", "reg", "dir")),
    }
    codec = detector.codec
    if codec is not None:
        codec_cls = type(codec)
        c = codec.wire_channels
        parts["compress"] = Part("compress", (codec,), lambda x: codec_cls.compress(codec, x),
                                 (((C, H, W), torch.float32),), ("map",), ("code",))
        parts["restore"] = Part("restore", (codec,), lambda x: codec_cls.restore(codec, x),
                                (((c, H, W), torch.float32),), ("code",), ("map",))
    return parts


def part_key(detector, part: Part, backend: str) -> str:
    """sha256 of everything the exported graph depends on."""
    h = hashlib.sha256()
    meta = {"format": FORMAT, "part": part.name, "opset": OPSET, "torch": str(torch.__version__), "backend": backend,
            "backend_version": str(runtime_version(backend)), "config": detector.cfg.to_dict(),
            "inputs": [[list(s), str(d)] for s, d in part.inputs]}
    h.update(json.dumps(meta, sort_keys=True, default=str).encode())
    for m in part.modules:
        for name, t in m.state_dict().items():
            t = t.detach().cpu().contiguous()
            h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------- export
def export_onnx(part: Part, path: Path) -> None:
    """Trace ``part.reference`` (eval mode, batch 1, dynamic batch axis) to an ONNX file at ``path``."""
    examples = tuple(torch.zeros((1, *shape), dtype=dtype) for shape, dtype in part.inputs)
    graph = _Graph(part.reference, *part.modules).eval()
    dynamic = {n: {0: "batch"} for n in (*part.input_names, *part.output_names)}
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation and the tracer's shape notes
        torch.onnx.export(graph, examples, str(path), dynamo=False, opset_version=OPSET, do_constant_folding=True,
                          input_names=list(part.input_names), output_names=list(part.output_names),
                          dynamic_axes=dynamic)


def _atomic_target(path: Path, suffix: str) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=suffix)
    os.close(fd)
    os.chmod(tmp, 0o644)  # mkstemp's 0600 would hide a shared cache from other users
    return Path(tmp)


def build_artifact(part: Part, backend: str, path: Path) -> None:
    """Export ``part`` for ``backend`` to ``path`` (.onnx for onnxruntime, OpenVINO IR .xml + .bin)."""
    onnx_tmp = _atomic_target(path, ".onnx")
    try:
        export_onnx(part, onnx_tmp)
        if backend == "onnxruntime":
            os.replace(onnx_tmp, path)
            return
        import openvino as ov
        model = ov.convert_model(str(onnx_tmp))
        xml_tmp = _atomic_target(path, ".xml")
        try:
            ov.save_model(model, str(xml_tmp), compress_to_fp16=False)  # keep f32 weights
            os.replace(xml_tmp.with_suffix(".bin"), path.with_suffix(".bin"))
            os.replace(xml_tmp, path)  # the .xml last: its presence means the entry is complete
        finally:
            for f in (xml_tmp, xml_tmp.with_suffix(".bin")):
                f.unlink(missing_ok=True)
    finally:
        onnx_tmp.unlink(missing_ok=True)


# The parts quantised under precision "int8": the extractor and the RPN + head are nearly all of the dense
# work; the codec's 1 x 1 convolutions are small, and its code is the message
INT8_PARTS = ("head", "extractor")
# its first inputs, run in fp32, calibrate its int8 graph; the graph is cached under their hash, so the same
# weights on the same first frames give the same graph
INT8_CALIBRATION_INPUTS = 8


def warm_up_calls(precision: str) -> int:
    """Calls before every part runs the graph it will keep: the first (export or cache load), or in int8 the
    calibration inputs (benchmarks leave them out of their timings)."""
    return INT8_CALIBRATION_INPUTS if precision == "int8" else 1


def calibration_hash(calibration: list[list[np.ndarray]]) -> str:
    h = hashlib.sha256()
    for arrays in calibration:
        for a in arrays:
            h.update(f"{a.dtype}:{a.shape};".encode())
            h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


class _Calibration:
    """The inputs onnxruntime's calibrator reads (its CalibrationDataReader interface)."""

    def __init__(self, input_names, calibration: list[list[np.ndarray]]):
        self._feeds = iter([dict(zip(input_names, arrays)) for arrays in calibration])

    def get_next(self):
        return next(self._feeds, None)


def quantize_int8(part: Part, path: Path, calibration: list[list[np.ndarray]]) -> None:
    """A QDQ int8 ONNX graph of ``part`` at ``path``, read by both runtimes: int8 weights per output channel,
    uint8 activations whose ranges are the min / max over ``calibration`` (onnxruntime's static quantisation)."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=path.parent, prefix=".int8-") as tmp:
        fp32, prepared, out = Path(tmp) / "fp32.onnx", Path(tmp) / "prepared.onnx", Path(tmp) / "int8.onnx"
        export_onnx(part, fp32)
        quant_pre_process(str(fp32), str(prepared))  # shape inference and folding, as the quantiser expects
        quantize_static(str(prepared), str(out), _Calibration(part.input_names, calibration),
                        quant_format=QuantFormat.QDQ, per_channel=True, activation_type=QuantType.QUInt8,
                        weight_type=QuantType.QInt8, calibrate_method=CalibrationMethod.MinMax)
        os.chmod(out, 0o644)
        os.replace(out, path)


# ---------------------------------------------------------------------------------------------- runners
class OrtRunner:
    def __init__(self, path: Path, threads: int, input_names, output_names, precision: str = "fp32"):
        # precision: fp32, or int8 for a quantised graph (coff.model.runtime.resolve_precision refuses bf16 here)
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3
        # Its idle threads would spin after each run and steal the cores from the torch work between runs
        # (voxeliser, warp, NMS): that doubled the receiver's warp on 2 cores (docs/benchmarks.md)
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self.input_names = list(input_names)

    def __call__(self, arrays: list[np.ndarray]) -> list[np.ndarray]:
        return self.session.run(None, dict(zip(self.input_names, arrays)))


_ov_core = None


class OvRunner:
    def __init__(self, path: Path, threads: int, input_names, output_names, precision: str = "fp32"):
        import openvino as ov

        global _ov_core
        if _ov_core is None:
            _ov_core = ov.Core()
        # always explicit: on a CPU with bfloat16, OpenVINO's own default is bf16, which moves the head maps by 0.03
        config = {"INFERENCE_PRECISION_HINT": {"fp32": "f32", "int8": "f32"}.get(precision, precision),
                  "INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY"}
        self.compiled = _ov_core.compile_model(_ov_core.read_model(str(path)), "CPU", config)
        self.request = self.compiled.create_infer_request()
        self.outputs = len(output_names)

    def __call__(self, arrays: list[np.ndarray]) -> list[np.ndarray]:
        self.request.infer(arrays)
        # the request's output buffers are reused by the next call: copy them out
        return [np.array(self.request.get_output_tensor(i).data, copy=True) for i in range(self.outputs)]


RUNNERS = {"onnxruntime": OrtRunner, "openvino": OvRunner}  # the runtimes of coff.model.runtime.AUTO_ORDER
SUFFIX = {"onnxruntime": ".onnx", "openvino": ".xml"}


# ---------------------------------------------------------------------------------------------- accelerator
def _warn(key: str, message: str) -> None:
    warnings.warn(message, RuntimeWarning, stacklevel=4)


CHOICE_FORMAT = 3  # bump when how "auto" chooses changes (2: timed after a torch op; 3: RUNTIME_MARGIN)
# A runtime must beat eager torch by this factor to be chosen: timed alone, even after a torch op, the
# runtimes looked faster than they ran in the pipeline (coff eval of 81 frames: auto fp32 152.6 s against
# torch's 131.6 s with the plain fastest), and ties went either way with the host's load.
RUNTIME_MARGIN = 1.2
CHOICE_ROUNDS = 7  # interleaved timed rounds when "auto" chooses a part's runtime (after two warm-up calls each)


@functools.cache
def cpu_name() -> str:
    """The CPU's model name (what a measured choice of runtime is valid for)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


class TorchRunner:
    """A part's eager torch implementation behind the runners' interface (a candidate of "auto")."""

    def __init__(self, part: "Part"):
        self.reference = part.reference

    def __call__(self, arrays: list[np.ndarray]) -> list[np.ndarray]:
        with torch.no_grad():
            out = self.reference(*(torch.from_numpy(a) for a in arrays))
        return [o.numpy() for o in (out if isinstance(out, tuple) else (out,))]


_WAKE = None


def wake_torch() -> None:
    """One small parallel torch op, as the pipeline runs between its dense parts.

    After it torch's OpenMP threads keep spinning for a while (GNU OpenMP's default wait policy), and
    a runtime's threads that start then share the cores with them: OpenVINO's RPN + head took 32 ms
    after a torch op against 23 ms alone (12.8 -> 17.8 ms in bf16; no change with
    ``OMP_WAIT_POLICY=PASSIVE``).  Timing each candidate after it makes "auto" choose for the pipeline.
    """
    global _WAKE
    if _WAKE is None:
        _WAKE = torch.zeros(1 << 20)
    with torch.no_grad():
        _WAKE.add_(1.0)


def time_runners(runners: dict[str, Callable], arrays: list[np.ndarray], rounds: int = CHOICE_ROUNDS) -> dict[str, float]:
    """Median ms per runner over ``rounds`` interleaved calls (a load drift hits all alike), after two warm-ups;
    each call right after :func:`wake_torch`, as in the pipeline."""
    for runner in runners.values():
        for _ in range(2):
            runner(arrays)
    ms: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(rounds):
        for name, runner in runners.items():
            wake_torch()
            start = time.perf_counter()
            runner(arrays)
            ms[name].append(1e3 * (time.perf_counter() - start))
    return {name: float(np.median(t)) for name, t in ms.items()}


class Accelerator:
    """The runtime state installed on one detector by :func:`install`.

    A copy or a pickle of the detector (``copy.deepcopy``, ``torch.save``) carries the backend and the
    cache folder, not the sessions: the copy builds its own on its first call.
    """

    def __init__(self, detector: nn.Module, backend: str, cache: Path, warn: Callable[[str, str], None] = _warn,
                 precision: str = "fp32"):
        self.detector, self.backend, self.cache, self.warn = detector, backend, cache, warn
        self.precision = precision
        self.parts: dict[str, Part] | None = None  # built on the first call (a copy's detector may be half-made)
        self.exports: list[str] = []  # parts exported by this accelerator (tests)
        self.loads: list[str] = []  # parts whose runner was built (from the cache or an export)
        self.timed: list[str] = []  # parts whose runtime "auto" measured here (not read from a cached choice)
        self.lock = threading.Lock()

    def __getstate__(self) -> dict:
        return {"detector": self.detector, "backend": self.backend, "cache": self.cache, "warn": self.warn,
                "precision": self.precision}

    def describe(self) -> str:
        """The backend in words: the runtime(s) the parts run on, and " bf16" in bfloat16."""
        chosen = {} if self.parts is None else {n: p.backend for n, p in self.parts.items() if p.backend}
        if self.backend != "auto" or not chosen:
            name = self.backend
        elif len(set(chosen.values())) == 1:
            name = next(iter(chosen.values()))
        else:
            name = "auto (" + ", ".join(f"{n}: {b}" for n, b in sorted(chosen.items())) + ")"
        return name + ("" if self.precision == "fp32" else f" {self.precision}")

    def __setstate__(self, state: dict) -> None:
        self.__init__(**state)

    def eligible(self, part: Part, args: tuple) -> bool:
        if part.failed or any(m.training for m in part.modules):
            return False
        if torch.jit.is_tracing() or torch.jit.is_scripting() or torch.compiler.is_compiling():
            return False
        if torch.is_grad_enabled() and (any(a.requires_grad for a in args)
                                        or any(t.requires_grad for t in part.tensors())):
            return False
        if len(args) != len(part.inputs):
            return False
        for a, (shape, dtype) in zip(args, part.inputs):
            if not isinstance(a, Tensor) or a.device.type != "cpu" or a.dtype != dtype or a.ndim != len(shape) + 1 \
                    or tuple(a.shape[1:]) != shape or a.shape[0] < 1:
                return False
        return True

    def _stem(self, part: Part, key: str) -> str:
        H, W = self.detector.cfg.grid.map_shape
        return f"{part.name}-{getattr(self.detector, 'model_id', 'model')}-{H}x{W}-{key[:16]}"

    def part_precision(self, part: Part) -> str:
        """What ``part`` runs in: "int8" quantises :data:`INT8_PARTS`, and the other parts then run fp32."""
        if self.precision == "int8":
            return "int8" if part.name in INT8_PARTS else "fp32"
        return self.precision

    def _artifact(self, part: Part, backend: str) -> tuple[Path, Callable[[Path], None]]:
        """Where ``part``'s graph for ``backend`` is cached, and how to build it there."""
        if self.part_precision(part) == "int8":  # one QDQ .onnx, read by both runtimes
            key = hashlib.sha256((part_key(self.detector, part, "onnxruntime") + part.calibrated).encode()).hexdigest()
            return self.cache / f"{self._stem(part, key)}-int8.onnx", lambda p: quantize_int8(part, p, part.calibration)
        path = self.cache / f"{self._stem(part, part_key(self.detector, part, backend))}{SUFFIX[backend]}"
        return path, lambda p: build_artifact(part, backend, p)

    def load(self, part: Part, backend: str, threads: int):
        """A runner of ``part`` on ``backend``, exporting it into the cache first when it is not there."""
        path, build = self._artifact(part, backend)
        if not path.is_file():
            log.info("exporting the %s for %s to %s", part.name, backend, path)
            build(path)
            self.exports.append(part.name)
        self.loads.append(part.name)
        part.path = path
        return RUNNERS[backend](path, threads, part.input_names, part.output_names, self.part_precision(part))

    def calibrating(self, part: Part, arrays: list[np.ndarray]) -> bool:
        """int8: whether ``part`` still collects its calibration inputs (this call then runs in eager torch)."""
        if self.part_precision(part) != "int8" or part.calibrated:
            return False
        for row in range(arrays[0].shape[0]):
            if len(part.calibration) < INT8_CALIBRATION_INPUTS:
                part.calibration.append([np.array(a[row:row + 1], copy=True) for a in arrays])
        if len(part.calibration) < INT8_CALIBRATION_INPUTS:
            return True
        part.calibrated = calibration_hash(part.calibration)
        return False

    def choose(self, part: Part, threads: int, arrays: list[np.ndarray]):
        """(backend, runner) of the runtime faster on this CPU for ``part``: read from the cache, or timed."""
        # what the timings depend on; glibc reusing freed maps (keep_freed_memory) makes torch's parts faster
        conditions = {"cpu": cpu_name(), "threads": threads, "precision": self.part_precision(part),
                      "calibration": part.calibrated, "malloc_tuned": malloc_tuned(),
                      "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY", ""), "choice": CHOICE_FORMAT}
        ident = json.dumps({"keys": {b: part_key(self.detector, part, b) for b in RUNNERS}, **conditions},
                           sort_keys=True)
        path = self.cache / f"choice-{self._stem(part, hashlib.sha256(ident.encode()).hexdigest())}.json"
        try:
            backend = json.loads(path.read_text())["backend"]
            if backend == "torch":
                return backend, TorchRunner(part)
            if backend in RUNNERS:
                return backend, self.load(part, backend, threads)
        except (OSError, ValueError, KeyError, TypeError):
            pass  # no choice made yet on this CPU, or an unreadable one: time it
        runners: dict[str, Callable] = {}
        for b in RUNNERS:  # a runtime that cannot take the part leaves the others
            try:
                runners[b] = self.load(part, b, threads)
            except Exception as err:
                log.info("%s cannot run the %s: %s", b, part.name, err)
        runners["torch"] = TorchRunner(part)  # a small part can be faster in torch than across numpy
        ms = time_runners(runners, arrays)
        fastest = min((b for b in ms if b != "torch"), key=ms.get, default="torch")
        backend = fastest if ms[fastest] * RUNTIME_MARGIN <= ms["torch"] else "torch"
        self.timed.append(part.name)
        tmp = _atomic_target(path, ".json")
        tmp.write_text(json.dumps({"backend": backend, "median_ms": ms, **conditions}, indent=1))
        os.replace(tmp, path)
        log.info("the %s runs on %s here (%s)", part.name, backend, ", ".join(f"{b} {t:.1f} ms" for b, t in ms.items()))
        return backend, runners[backend]

    def build(self, part: Part, threads: int, arrays: list[np.ndarray]) -> None:
        """(Re)build the part's runner: a :class:`TorchRunner` when "auto" found torch faster."""
        fingerprint = part.current_fingerprint()
        if self.backend == "auto":
            part.backend, part.runner = self.choose(part, threads, arrays)
        else:
            part.backend, part.runner = self.backend, self.load(part, self.backend, threads)
        part.fingerprint, part.threads = fingerprint, threads

    def run(self, name: str, *args: Tensor) -> list[Tensor] | None:
        """The part's outputs from the runtime, or None when eager torch must run it."""
        if self.parts is None:
            self.parts = _parts(self.detector)
        part = self.parts.get(name)
        if part is None or not self.eligible(part, args):
            return None
        threads = torch.get_num_threads()
        if part.fresh(threads) and isinstance(part.runner, TorchRunner):
            return None  # "auto" chose torch for this part: the caller's own path, at no cost
        arrays = [a.detach().contiguous().numpy() for a in args]
        with self.lock:
            if not part.fresh(threads):
                if self.calibrating(part, arrays):
                    return None
                try:
                    self.build(part, threads, arrays)
                except Exception as err:  # an op the exporter or the runtime does not take, a read-only cache, ...
                    part.failed = True
                    self.warn(f"failed:{self.backend}:{name}", f"{self.backend} could not run the detector's {name} "
                              f"({type(err).__name__}: {err}); it runs in eager torch")
                    return None
            if isinstance(part.runner, TorchRunner):
                return None  # eager torch, the caller's own path
            outputs = part.runner(arrays)
        return [torch.from_numpy(o) for o in outputs]


class _Hooks:
    """The callables installed on the detector: bound methods, so that a copy of the detector calls its own."""

    def __init__(self, accelerator: Accelerator):
        self.accelerator = accelerator

    def head(self, fused: Tensor) -> HeadOutput:
        detector = self.accelerator.detector
        out = self.accelerator.run("head", fused)
        return type(detector).head(detector, fused) if out is None else HeadOutput(*out)

    def extractor(self, pseudo_image: Tensor, occupied: Tensor) -> Tensor:
        backbone = self.accelerator.detector.backbone
        out = self.accelerator.run("extractor", pseudo_image.permute(0, 2, 3, 1), occupied)
        return type(backbone).forward(backbone, pseudo_image, occupied) if out is None else out[0]

    def compress(self, fmap: Tensor) -> Tensor:
        codec = self.accelerator.detector.codec
        out = self.accelerator.run("compress", fmap)
        return type(codec).compress(codec, fmap) if out is None else out[0]

    def restore(self, code: Tensor) -> Tensor:
        codec = self.accelerator.detector.codec
        out = self.accelerator.run("restore", code)
        return type(codec).restore(codec, code) if out is None else out[0]


def install(detector, backend: str, cache: Path, warn: Callable[[str, str], None] | None = None,
            precision: str = "fp32") -> Accelerator:
    """Install runtime-backed callables on ``detector`` (see :func:`coff.model.runtime.accelerate`).

    ``backend`` is a runtime or "auto" (each part on the faster of :data:`RUNNERS`, timed on its
    first call); ``warn(key, message)`` reports a part that falls back to torch (coff.model.runtime: once
    per key).
    """
    accelerator = Accelerator(detector, backend, cache, warn or _warn, precision)
    hooks = _Hooks(accelerator)
    # instance attributes shadow the class's methods; state_dict, .to() and training are untouched
    object.__setattr__(detector, "_coff_runtime", accelerator)
    object.__setattr__(detector, "head", hooks.head)
    object.__setattr__(detector.backbone, "forward", hooks.extractor)
    if detector.codec is not None:
        object.__setattr__(detector.codec, "compress", hooks.compress)
        object.__setattr__(detector.codec, "restore", hooks.restore)
    return accelerator


def uninstall(detector) -> None:
    """Remove what :func:`install` put on ``detector`` (eager torch everywhere again)."""
    for owner, names in ((detector, ("_coff_runtime", "head")), (getattr(detector, "backbone", None), ("forward",)),
                         (getattr(detector, "codec", None), ("compress", "restore"))):
        if owner is not None:
            for name in names:
                owner.__dict__.pop(name, None)
