"""Saved-output regression: a silent change of the detector's behaviour fails here.

Regenerate the reference after an intended change: .venv/bin/python tests/model/make_regression.py
"""
import importlib.util
from pathlib import Path

import torch
from safetensors.torch import load_file

HERE = Path(__file__).parent
_spec = importlib.util.spec_from_file_location("model_make_regression", HERE / "make_regression.py")
make_regression = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_regression)


def test_outputs_match_saved_reference():
    saved = load_file(str(make_regression.PATH))
    det, _ = make_regression.regression_inputs()
    det.load_state_dict({k[len("weights."):]: v for k, v in saved.items() if k.startswith("weights.")})
    clouds = [saved[f"in.cloud{i}"] for i in range(2)]
    outputs = make_regression.compute_outputs(det, clouds)
    for key, value in outputs.items():
        ref = saved[key]
        assert value.shape == ref.shape, key
        assert torch.allclose(value, ref, rtol=1e-4, atol=1e-4), f"{key}: max diff {(value - ref).abs().max()}"
    assert torch.count_nonzero(saved["out.maps"]) > 0  # the reference itself is not trivial
