"""The inference runtime (coff.model.runtime): agreement with eager torch, the graph cache, the fallback.

Tolerance (fp32, docs/model.md "Inference backends"): the head maps of ONNX Runtime and of OpenVINO
(INFERENCE_PRECISION_HINT f32) differ from eager torch's by at most ``HEAD_ATOL`` = 1e-4 in absolute
value (measured: about 2e-6 for both on the shipped fcooper weights); maps after the extractor by
at most 1e-5 relative to their largest value, with exactly the same zero background.
"""
from __future__ import annotations

import json
import sys
import warnings

import numpy as np
import pytest
import torch

from coff.geometry.grid import BEVGrid
from coff.model import export, runtime
from coff.model.detector import load_detector
from coff.model.runtime import accelerate, backend_of

HEAD_ATOL = 1e-4
MAP_RTOL = 1e-5
SMALL_GRID = BEVGrid(x_range=(0.0, 25.6), y_range=(-12.8, 12.8))
RUNTIMES = [pytest.param(name, marks=pytest.mark.skipif(runtime.runtime_available(name) is not None,
                                                        reason=f"{name} is not installed"))
            for name in runtime.RUNTIMES]


def _cloud(seed: int, n: int = 3000) -> torch.Tensor:
    """A sparse, real-looking (N, 4) cloud in the small grid: a ground plane and a few car-sized blobs."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(0, 25.6, n), rng.uniform(-12.8, 12.8, n), rng.normal(-1.8, 0.05, n),
                              rng.uniform(0, 1, n)])
    blobs = []
    for cx, cy in rng.uniform((3, -10), (23, 10), size=(4, 2)):
        m = n // 8
        blobs.append(np.column_stack([rng.normal(cx, 1.2, m), rng.normal(cy, 0.6, m), rng.uniform(-1.8, -0.3, m),
                                      rng.uniform(0, 1, m)]))
    return torch.from_numpy(np.concatenate([ground, *blobs]).astype(np.float32))


def _randomise_batchnorm(detector) -> None:
    """Statistics away from (0, 1) so that the exported graph's folded BatchNorm is exercised."""
    gen = torch.Generator().manual_seed(1)
    for m in detector.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.copy_(torch.rand(m.num_features, generator=gen) * 0.2 - 0.1)
            m.running_var.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=gen) + 0.5)
            m.bias.data.copy_(torch.rand(m.num_features, generator=gen) * 0.2 - 0.1)


@pytest.fixture
def tiny(make_detector):
    """A tiny split-"extractor" detector with a codec, eval mode, non-trivial BatchNorm."""
    detector = make_detector(split="extractor", wire_channels=8, extractor_channels=32)
    _randomise_batchnorm(detector)
    return detector.eval()


def _stages(detector, clouds):
    """(pseudo image, occupancy, map, code, restored, head maps) of the clouds, no grad."""
    with torch.no_grad():
        pillars = detector.voxelizer(clouds)
        pseudo = detector.encoder(pillars)
        fmap = detector.backbone(pseudo, pillars.occupied)
        code = detector.codec.compress(fmap) if detector.codec is not None else None
        restored = detector.codec.restore(code) if code is not None else None
        return pseudo, pillars.occupied, fmap, code, restored, detector.head(fmap)


def _max_diff(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max())


@pytest.mark.parametrize("backend", RUNTIMES)
def test_runtime_matches_torch_every_part(tiny, backend, tmp_path):
    clouds = [_cloud(0), _cloud(1)]  # batch 2: the graphs' batch axis is dynamic
    pseudo, occupied, fmap, code, restored, out = _stages(tiny, clouds)
    accelerate(tiny, backend, cache=tmp_path)
    assert backend_of(tiny) == backend
    with torch.no_grad():
        fmap_rt = tiny.backbone(pseudo, occupied)
        code_rt = tiny.codec.compress(fmap)
        restored_rt = tiny.codec.restore(code)
        out_rt = tiny.head(fmap)
        round_trip = tiny.over_the_wire(fmap)  # codec.forward goes through the installed compress / restore
    assert sorted(tiny._coff_runtime.loads) == ["compress", "extractor", "head", "restore"]
    scale = float(fmap.abs().max())
    assert _max_diff(fmap_rt, fmap) <= MAP_RTOL * scale
    assert torch.equal(fmap_rt == 0, fmap == 0)  # the zero background is exact
    assert _max_diff(code_rt, code) <= MAP_RTOL * max(1.0, float(code.abs().max()))
    assert torch.equal(code_rt == 0, code == 0)
    assert _max_diff(restored_rt, restored) <= MAP_RTOL * max(1.0, float(restored.abs().max()))
    assert _max_diff(round_trip, restored) <= MAP_RTOL * max(1.0, float(restored.abs().max()))
    for name in ("cls", "reg", "dir"):
        assert getattr(out_rt, name).shape == getattr(out, name).shape
        assert _max_diff(getattr(out_rt, name), getattr(out, name)) <= HEAD_ATOL, name


@pytest.mark.parametrize("backend", RUNTIMES)
def test_shipped_weights_same_boxes(backend, tmp_path, monkeypatch):
    """The shipped fcooper weights on the small grid: the runtime's boxes are torch's."""
    monkeypatch.setenv("COFF_CACHE_DIR", str(tmp_path))
    eager = load_detector("fcooper", grid=SMALL_GRID, backend="torch")
    fast = load_detector("fcooper", grid=SMALL_GRID, backend=backend)
    assert backend_of(eager) == "torch" and backend_of(fast) == backend
    clouds = [_cloud(2, 6000)]
    with torch.no_grad():
        maps = eager.encode_batch(clouds)
        maps_rt = fast.encode_batch(clouds)
        out, out_rt = eager.head(maps), fast.head(maps)
        dets, dets_rt = eager.decode(out, score_threshold=0.05)[0], fast.decode(out_rt, score_threshold=0.05)[0]
        dets_full = fast.decode(fast.head(maps_rt), score_threshold=0.05)[0]  # the whole runtime path
    assert list(tmp_path.glob("runtime/head-*"))  # COFF_CACHE_DIR/runtime holds the graphs
    for name in ("cls", "reg", "dir"):
        assert _max_diff(getattr(out_rt, name), getattr(out, name)) <= HEAD_ATOL, name
    assert len(dets.boxes) > 0
    for d in (dets_rt, dets_full):
        assert len(d.boxes) == len(dets.boxes)
        np.testing.assert_allclose(d.boxes, dets.boxes, atol=1e-4)
        np.testing.assert_allclose(d.scores, dets.scores, atol=1e-5)


def test_cache_reused_then_rebuilt_when_weights_or_grid_change(make_detector, tmp_path):
    backend = next((b for b in runtime.AUTO_ORDER if runtime.runtime_available(b) is None), None)
    if backend is None:
        pytest.skip("no runtime installed")
    x = torch.rand(1, 64, 32, 32)
    first = accelerate(make_detector().eval(), backend, cache=tmp_path)
    with torch.no_grad():
        first.head(x)
    assert first._coff_runtime.exports == ["head"]
    entries = sorted(p.name for p in tmp_path.iterdir())

    second = accelerate(make_detector().eval(), backend, cache=tmp_path)  # same seed: the same weights
    with torch.no_grad():
        second.head(x)
    assert second._coff_runtime.exports == [] and second._coff_runtime.loads == ["head"]
    assert sorted(p.name for p in tmp_path.iterdir()) == entries

    with torch.no_grad():
        second.anchor_head.conv_cls.bias.add_(0.5)  # weights changed in place: the graph is stale
        out = second.head(x)
        expected = type(second).head(second, x)
    assert second._coff_runtime.exports == ["head"]
    assert _max_diff(out.cls, expected.cls) <= HEAD_ATOL

    wide = make_detector(grid=BEVGrid(x_range=(0.0, 25.6), y_range=(-25.6, 25.6)))  # same weights, another grid
    accelerate(wide.eval(), backend, cache=tmp_path)
    with torch.no_grad():
        wide.head(torch.rand(1, 64, 64, 32))
    assert wide._coff_runtime.exports == ["head"]


def test_torch_runs_training_gradients_and_other_shapes(make_detector, tmp_path):
    backend = next((b for b in runtime.AUTO_ORDER if runtime.runtime_available(b) is None), None)
    if backend is None:
        pytest.skip("no runtime installed")
    detector = accelerate(make_detector(), backend, cache=tmp_path)
    x = torch.rand(1, 64, 32, 32)
    assert detector.head(x).cls.grad_fn is not None  # training mode: autograd, eager torch
    detector.eval()
    x.requires_grad_(True)
    assert detector.head(x).cls.grad_fn is not None  # eval mode but a gradient is asked for (PGD)
    with torch.no_grad():
        detector.head(torch.rand(1, 64, 16, 16))  # not the grid's shape
    assert detector._coff_runtime.loads == []
    with torch.no_grad():
        assert detector.head(x).cls.grad_fn is None
    assert detector._coff_runtime.loads == ["head"]
    accelerate(detector, "torch")  # removes the runtime again
    assert backend_of(detector) == "torch" and "head" not in vars(detector)


@pytest.mark.parametrize("backend", ["openvino", "onnxruntime", "auto"])
def test_missing_runtime_falls_back_to_torch_with_one_warning(make_detector, backend, monkeypatch):
    for name in runtime.RUNTIMES:
        monkeypatch.setitem(sys.modules, name, None)  # import now raises ImportError
    monkeypatch.setattr(runtime, "_warned", set())
    with pytest.warns(RuntimeWarning, match="eager torch") as record:
        first = accelerate(make_detector().eval(), backend)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        second = accelerate(make_detector().eval(), backend)  # no second warning
    assert len(record) == 1
    assert backend_of(first) == backend_of(second) == "torch"
    with torch.no_grad():
        assert first.head(torch.rand(1, 64, 32, 32)).cls.shape == (1, 2, 32, 32)


def test_bad_backend_name_is_a_value_error(make_detector):
    with pytest.raises(ValueError, match="unknown inference backend 'tensorrt'; choose from auto, torch"):
        accelerate(make_detector(), "tensorrt")
    with pytest.raises(ValueError, match="unknown inference backend"):
        runtime.set_default_backend("onnx")


def test_cuda_and_torch_resolve_to_torch():
    assert runtime.resolve_backend("auto", "cuda:0") == "torch"
    assert runtime.resolve_backend("onnxruntime", torch.device("cuda")) == "torch"
    assert runtime.resolve_backend("torch") == "torch"


def test_cache_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("COFF_CACHE_DIR", str(tmp_path / "c"))
    assert runtime.cache_dir() == tmp_path / "c" / "runtime"
    monkeypatch.delenv("COFF_CACHE_DIR")
    monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    assert runtime.cache_dir() == tmp_path / ".cache" / "coff" / "runtime"


def test_commands_take_backend_and_restore_the_default(monkeypatch):
    from coff.cli import build_parser, main

    parser = build_parser()
    assert parser.parse_args(["detect", "--data", "d", "--out", "o"]).backend == "auto"
    assert parser.parse_args(["eval", "--data", "d", "--backend", "torch"]).backend == "torch"
    node = ["node", "receiver", "--data", "d", "--scenario", "s", "--cav", "1", "--trust", "t", "--out", "o"]
    assert parser.parse_args(node + ["--backend", "openvino"]).backend == "openvino"
    with pytest.raises(SystemExit):
        parser.parse_args(["detect", "--data", "d", "--out", "o", "--backend", "tensorrt"])

    seen = []

    def fake_detect(args):
        seen.append(runtime.default_backend())
        return 0

    real = build_parser  # main builds its own parser: make its detect command the fake one
    monkeypatch.setattr("coff.cli.build_parser", lambda: _with_func(real(), "detect", fake_detect))
    assert main(["detect", "--data", "d", "--out", "o", "--backend", "onnxruntime"]) == 0
    assert seen == ["onnxruntime"] and runtime.default_backend() == "torch"


def _with_func(parser, command, func):
    for action in parser._subparsers._group_actions:
        action.choices[command].set_defaults(func=func)
    return parser


def test_export_key_covers_weights_and_grid(make_detector):
    if runtime.runtime_available("onnxruntime") is not None:
        pytest.skip("onnxruntime is not installed")
    a, b = make_detector().eval(), make_detector().eval()
    key = lambda d: export.part_key(d, export._parts(d)["head"], "onnxruntime")  # noqa: E731
    assert key(a) == key(b)
    with torch.no_grad():
        b.anchor_head.conv_reg.weight[0, 0] += 1e-3
    assert key(a) != key(b)
    assert key(a) != key(make_detector(grid=BEVGrid(x_range=(0.0, 25.6), y_range=(-25.6, 25.6))).eval())


def test_a_part_that_fails_to_export_runs_in_torch_with_one_warning(make_detector, tmp_path, monkeypatch):
    backend = next((b for b in runtime.AUTO_ORDER if runtime.runtime_available(b) is None), None)
    if backend is None:
        pytest.skip("no runtime installed")

    def broken(part, path):
        raise RuntimeError("unsupported operator")

    monkeypatch.setattr(export, "export_onnx", broken)
    monkeypatch.setattr(runtime, "_warned", set())
    detector = accelerate(make_detector().eval(), backend, cache=tmp_path)
    x = torch.rand(1, 64, 32, 32)
    with torch.no_grad(), pytest.warns(RuntimeWarning, match="unsupported operator") as record:
        out = detector.head(x)
        again = detector.head(x)
    assert len(record) == 1 and torch.equal(out.cls, again.cls)
    assert torch.equal(out.cls, type(detector).head(detector, x).cls)
    assert not list(tmp_path.iterdir())  # no half-written cache entry


def test_a_copy_or_pickle_of_an_accelerated_detector_runs_its_own_weights(make_detector, tmp_path):
    import copy
    import io

    backend = next((b for b in runtime.AUTO_ORDER if runtime.runtime_available(b) is None), None)
    if backend is None:
        pytest.skip("no runtime installed")
    original = accelerate(make_detector().eval(), backend, cache=tmp_path)
    x = torch.rand(1, 64, 32, 32)
    with torch.no_grad():
        before = original.head(x).cls
        twin = copy.deepcopy(original)
        twin.anchor_head.conv_cls.bias.add_(1.0)
        buffer = io.BytesIO()
        torch.save(twin, buffer)
        buffer.seek(0)
        loaded = torch.load(buffer, weights_only=False)
        for det in (twin, loaded):
            assert backend_of(det) == backend and det._coff_runtime.detector is det
            assert _max_diff(det.head(x).cls, before + 1.0) <= HEAD_ATOL
            assert det._coff_runtime.loads == ["head"]
        assert torch.equal(original.head(x).cls, before)


BOTH = pytest.mark.skipif(any(runtime.runtime_available(n) is not None for n in runtime.AUTO_ORDER),
                          reason="auto chooses between runtimes only when both are installed")


@BOTH
def test_auto_times_each_part_once_per_cpu_and_caches_the_choice(make_detector, tmp_path, monkeypatch):
    x = torch.rand(1, 64, 32, 32)
    first = accelerate(make_detector().eval(), "auto", cache=tmp_path)
    assert backend_of(first) == "auto"  # nothing chosen before the first call
    with torch.no_grad():
        out, expected = first.head(x), type(first).head(first, x)
    chosen = first._coff_runtime.parts["head"].backend
    assert chosen in (*runtime.AUTO_ORDER, "torch") and backend_of(first) == chosen
    assert first._coff_runtime.timed == ["head"]
    (choice,) = tmp_path.glob("choice-head-*.json")
    record = json.loads(choice.read_text())
    assert record["backend"] == chosen and set(record["median_ms"]) == {*runtime.AUTO_ORDER, "torch"}
    ms = record["median_ms"]
    fastest = min((b for b in ms if b != "torch"), key=ms.get)
    assert record["backend"] == (fastest if ms[fastest] * export.RUNTIME_MARGIN <= ms["torch"] else "torch")
    assert _max_diff(out.cls, expected.cls) <= HEAD_ATOL

    other = next(b for b in runtime.AUTO_ORDER if b != chosen)  # a choice on record is obeyed, not re-timed
    choice.write_text(json.dumps({**record, "backend": other}))
    second = accelerate(make_detector().eval(), "auto", cache=tmp_path)
    with torch.no_grad():
        second.head(x)
    assert second._coff_runtime.timed == [] and backend_of(second) == other

    choice.write_text("{not json")  # an unreadable choice is measured again and rewritten
    third = accelerate(make_detector().eval(), "auto", cache=tmp_path)
    with torch.no_grad():
        third.head(x)
    assert third._coff_runtime.timed == ["head"] and json.loads(choice.read_text())["backend"] in record["median_ms"]

    monkeypatch.setattr(export, "cpu_name", lambda: "another CPU")  # another CPU makes its own choice
    fourth = accelerate(make_detector().eval(), "auto", cache=tmp_path)
    with torch.no_grad():
        fourth.head(x)
    assert fourth._coff_runtime.timed == ["head"] and len(list(tmp_path.glob("choice-head-*.json"))) == 2


@BOTH
def test_auto_keeps_the_runtime_that_can_run_a_part(make_detector, tmp_path, monkeypatch):
    real = export.build_artifact

    def no_openvino(part, backend, path):
        if backend == "openvino":
            raise RuntimeError("unsupported operator")
        real(part, backend, path)

    monkeypatch.setattr(export, "build_artifact", no_openvino)
    detector = accelerate(make_detector().eval(), "auto", cache=tmp_path)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("error")  # the other runtime takes it: no fallback warning
        detector.head(torch.rand(1, 64, 32, 32))
    assert backend_of(detector) in ("onnxruntime", "torch")
    assert set(json.loads(next(tmp_path.glob("choice-head-*.json")).read_text())["median_ms"]) == {"onnxruntime", "torch"}


@BOTH
@pytest.mark.parametrize("openvino_ms, chosen", [(0.9, "torch"), (0.8, "openvino")])
def test_a_runtime_must_beat_torch_by_the_margin(make_detector, tmp_path, monkeypatch, openvino_ms, chosen):
    times = {"torch": 1.0, "onnxruntime": 0.95, "openvino": openvino_ms}  # margin 1.2: 0.9 ties, 0.8 wins
    monkeypatch.setattr(export, "time_runners", lambda runners, arrays: {b: times[b] for b in runners})
    detector = accelerate(make_detector().eval(), "auto", cache=tmp_path)
    with torch.no_grad():
        detector.head(torch.rand(1, 64, 32, 32))
    assert backend_of(detector) == chosen


@BOTH
def test_auto_runs_torch_for_a_part_torch_does_faster(make_detector, tmp_path, monkeypatch):
    monkeypatch.setattr(export, "time_runners", lambda runners, arrays: {b: 1.0 if b == "torch" else 2.0 for b in runners})
    detector = accelerate(make_detector().eval(), "auto", cache=tmp_path)
    x = torch.rand(1, 64, 32, 32)
    with torch.no_grad():
        out = detector.head(x)
        assert torch.equal(out.cls, type(detector).head(detector, x).cls)  # eager torch itself
    assert backend_of(detector) == "torch" and detector._coff_runtime.timed == ["head"]


BF16_ATOL = 0.1  # bf16 keeps 8 bits of mantissa: the shipped head maps moved by at most 0.03 (|max| about 4)


@pytest.mark.skipif(not runtime.bf16_supported(), reason="this CPU has no native bfloat16 in OpenVINO")
def test_bf16_head_maps_stay_close_to_torch_and_keep_the_boxes(tmp_path, monkeypatch):
    monkeypatch.setenv("COFF_CACHE_DIR", str(tmp_path))
    eager = load_detector("fcooper", grid=SMALL_GRID, backend="torch")
    fast = accelerate(load_detector("fcooper", grid=SMALL_GRID, backend="torch"), "openvino", precision="bf16")
    assert backend_of(fast) == "openvino bf16"
    with torch.no_grad():
        maps = eager.encode_batch([_cloud(2, 6000)])
        out, out_bf = eager.head(maps), fast.head(maps)
        dets, dets_bf = (d.decode(o, score_threshold=0.05)[0] for d, o in ((eager, out), (fast, out_bf)))
    diffs = {n: _max_diff(getattr(out_bf, n), getattr(out, n)) for n in ("cls", "reg", "dir")}
    assert all(d <= BF16_ATOL for d in diffs.values()), diffs
    assert max(diffs.values()) > 1e-4  # it did run in bf16, not f32
    assert len(dets.boxes) >= 10 and abs(len(dets_bf.boxes) - len(dets.boxes)) <= 2  # measured: 67 and 67
    # the same top boxes, matched by centre (two boxes of near-equal score may swap places in bf16)
    gap = np.linalg.norm(dets.boxes[:10, None, :2] - dets_bf.boxes[None, :, :2], axis=2)  # (10, n_bf)
    nearest = gap.argmin(axis=1)
    assert gap[np.arange(10), nearest].max() <= 0.2
    np.testing.assert_allclose(dets_bf.scores[nearest], dets.scores[:10], atol=0.02)  # measured: within 0.003


def test_bf16_is_refused_on_onnxruntime_and_checked_by_name(make_detector):
    if runtime.runtime_available("onnxruntime") is not None:
        pytest.skip("onnxruntime is not installed")
    with pytest.raises(ValueError, match="bf16 runs on openvino"):
        accelerate(make_detector().eval(), "onnxruntime", precision="bf16")
    with pytest.raises(ValueError, match="unknown inference precision 'fp8'"):
        runtime.set_default_precision("fp8")
    assert runtime.resolve_precision("torch", "bf16") == "fp32"


def test_bf16_without_cpu_support_runs_f32_with_a_warning(make_detector, tmp_path, monkeypatch):
    if runtime.runtime_available("openvino") is not None:
        pytest.skip("openvino is not installed")
    monkeypatch.setattr(runtime, "bf16_supported", lambda: False)
    monkeypatch.setattr(runtime, "_warned", set())
    with pytest.warns(RuntimeWarning, match="no native bfloat16"):
        detector = accelerate(make_detector().eval(), "openvino", cache=tmp_path, precision="bf16")
    assert backend_of(detector) == "openvino"


def test_commands_take_precision_and_restore_the_default(monkeypatch):
    from coff.cli import build_parser, main

    assert build_parser().parse_args(["eval", "--data", "d"]).precision == "fp32"
    seen = []
    real = build_parser
    monkeypatch.setattr("coff.cli.build_parser", lambda: _with_func(
        real(), "detect", lambda args: seen.append(runtime.default_precision()) or 0))
    assert main(["detect", "--data", "d", "--out", "o", "--precision", "bf16"]) == 0
    assert seen == ["bf16"] and runtime.default_precision() == "fp32"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_inference_commands_keep_freed_memory_and_training_does_not(monkeypatch):
    from coff.cli import build_parser, main

    calls = []
    monkeypatch.setattr(runtime, "keep_freed_memory", lambda: calls.append(1) or True)
    real = build_parser
    monkeypatch.setattr("coff.cli.build_parser", lambda: _with_func(_with_func(real(), "detect", lambda a: 0),
                                                                    "train", lambda a: 0))
    assert main(["detect", "--data", "d", "--out", "o"]) == 0 and calls == [1]
    assert main(["train", "--data", "d", "--out", "o"]) == 0 and calls == [1]
    monkeypatch.undo()
    assert runtime.keep_freed_memory() is True and runtime.keep_freed_memory() is True  # glibc takes it, twice


INT8_ATOL = 0.6  # 8-bit activations: the shipped head maps on held-out 360-degree maps moved by at most 0.36


def _calibrate_and_run(fast, eager, maps: list[torch.Tensor]) -> list:
    """Each map through ``fast`` and ``eager``; the int8 graph is built on the 8th call."""
    with torch.no_grad():
        return [(fast.head(m), eager.head(m)) for m in maps]


@pytest.mark.parametrize("name", RUNTIMES)
def test_int8_head_calibrates_on_its_first_inputs_keeps_the_boxes_and_is_cached_by_them(name, tmp_path):
    eager = load_detector("fcooper", grid=SMALL_GRID, backend="torch")
    fast = accelerate(load_detector("fcooper", grid=SMALL_GRID, backend="torch"), name, cache=tmp_path,
                      precision="int8")
    with torch.no_grad():
        maps = [eager.encode_batch([_cloud(seed, 6000)]) for seed in range(export.INT8_CALIBRATION_INPUTS + 1)]
    pairs = _calibrate_and_run(fast, eager, maps)
    calibration, quantised = pairs[:export.INT8_CALIBRATION_INPUTS - 1], pairs[export.INT8_CALIBRATION_INPUTS - 1:]
    assert all(torch.equal(f.cls, e.cls) for f, e in calibration)  # collected while eager torch ran them
    assert fast._coff_runtime.exports == ["head"] and backend_of(fast) == f"{name} int8"
    for f, e in quantised:
        diffs = {n: _max_diff(getattr(f, n), getattr(e, n)) for n in ("cls", "reg", "dir")}
        assert 1e-4 < max(diffs.values()) <= INT8_ATOL, diffs  # quantised, and close
    out, ref = quantised[-1]  # a map that was not among the calibration inputs
    dets, dets_q = (eager.decode(o, score_threshold=0.05)[0] for o in (ref, out))
    assert len(dets.boxes) >= 10 and abs(len(dets_q.boxes) - len(dets.boxes)) <= 0.1 * len(dets.boxes)
    dist = np.linalg.norm(dets.boxes[:10, None, :2] - dets_q.boxes[None, :, :2], axis=-1)
    nearest = dist.argmin(axis=1)
    gap, score_gap = dist.min(axis=1), np.abs(dets.scores[:10] - dets_q.scores[nearest])
    # each of the strongest boxes is still there (their order may swap); where two overlapping candidates
    # score within 0.01 of each other, int8 may swap which one NMS keeps (0.8 m apart on the 5,300-step file)
    assert ((gap < 0.3) | ((gap < 1.0) & (score_gap < 0.01))).all(), (gap, score_gap)

    again = accelerate(load_detector("fcooper", grid=SMALL_GRID, backend="torch"), name, cache=tmp_path,
                       precision="int8")
    _calibrate_and_run(again, eager, maps)
    assert again._coff_runtime.exports == [] and again._coff_runtime.loads == ["head"]  # the same inputs: cached
    other = accelerate(load_detector("fcooper", grid=SMALL_GRID, backend="torch"), name, cache=tmp_path,
                       precision="int8")
    _calibrate_and_run(other, eager, maps[1:] + maps[:1])
    assert other._coff_runtime.exports == ["head"]  # other first inputs: its own calibration
    assert len(list(tmp_path.glob("head-*-int8.onnx"))) == 2


def test_int8_quantises_the_extractor_and_the_head_not_the_codec(tiny, tmp_path):
    if runtime.runtime_available("onnxruntime") is not None:
        pytest.skip("onnxruntime is not installed")
    fast = accelerate(tiny, "onnxruntime", cache=tmp_path, precision="int8")
    accelerator = fast._coff_runtime
    parts = export._parts(fast)
    assert [accelerator.part_precision(p) for p in parts.values()] == ["int8", "int8", "fp32", "fp32"]
    assert list(parts) == ["extractor", "head", "compress", "restore"]
    assert runtime.resolve_precision("torch", "int8") == "fp32"



@pytest.mark.parametrize("name", RUNTIMES)
def test_int8_extractor_keeps_the_background_cells_exactly_zero(name, tmp_path):
    eager = load_detector("fcooper", grid=SMALL_GRID, backend="torch")
    fast = accelerate(load_detector("fcooper", grid=SMALL_GRID, backend="torch"), name, cache=tmp_path,
                      precision="int8")
    clouds = [_cloud(seed, 6000) for seed in range(export.INT8_CALIBRATION_INPUTS + 2)]
    with torch.no_grad():
        pairs = [(fast.encode_batch([c]), eager.encode_batch([c])) for c in clouds]
    assert "extractor" in fast._coff_runtime.exports
    for got, ref in pairs[export.INT8_CALIBRATION_INPUTS:]:  # quantised: the calibration saw other clouds
        background = ref.abs().sum(dim=1) == 0  # (B, H, W): cells with no point near them
        assert torch.equal(got.abs().sum(dim=1) == 0, background)  # the occupancy mask comes after the int8 convolutions
        assert 0 < _max_diff(got, ref) <= 0.05 * float(ref.abs().max())  # measured about 1.5 % on held-out maps


def test_int8_without_onnxruntime_runs_fp32_with_a_warning(make_detector, tmp_path, monkeypatch):
    if runtime.runtime_available("openvino") is not None:
        pytest.skip("openvino is not installed")
    real = runtime.runtime_available
    monkeypatch.setattr(runtime, "runtime_available",
                        lambda name: ImportError("no") if name == "onnxruntime" else real(name))
    monkeypatch.setattr(runtime, "_warned", set())
    with pytest.warns(RuntimeWarning, match="int8 needs onnxruntime"):
        detector = accelerate(make_detector().eval(), "openvino", cache=tmp_path, precision="int8")
    assert backend_of(detector) == "openvino" and runtime.precision_of(detector) == "fp32"
