"""Evaluation protocols: which detector runs each method, with the alignment it was trained with."""
import pytest
import torch
from safetensors.torch import save_file

from coff.eval.protocols import build_variants, load_weight_set
from coff.eval.records import EvalConfig
from coff.fusion.config import FusionConfig
from coff.fusion.pipeline import METHOD_WEIGHTS
from coff.model.config import save_config
from coff.model.detector import CooperativeDetector
from coff.train.synthetic import tiny_model_config


def _save(folder, align: str, seed: int):
    torch.manual_seed(seed)
    cfg = tiny_model_config()
    det = CooperativeDetector(cfg)
    folder.mkdir(parents=True)
    save_file({k: v.contiguous() for k, v in det.state_dict().items()}, str(folder / "model.safetensors"))
    save_config(folder / "config.yaml", cfg, fusion=FusionConfig(align=align).to_dict(), method=folder.name)


def test_per_method_uses_each_methods_weights_and_alignment(tmp_path):
    aligns = {"ego": "features", "early": "features", "fcooper": "points", "coff_noenh": "points", "coff": "features"}
    names = sorted(set(METHOD_WEIGHTS.values()))  # one weights file per name (late runs on ego's)
    aligns.update({name: "points" for name in names if name not in aligns})  # methods added since
    for k, name in enumerate(names):
        _save(tmp_path / name, aligns[name], k)
    weights, context = load_weight_set("per-method", weights_dir=tmp_path)
    assert weights.key("late") == "ego" and weights.key("coff") == "coff"
    assert weights.align == {name: aligns[name] for name in names}
    ids = {k: d.model_id for k, d in weights.detectors.items()}
    assert len(set(ids.values())) == len(names)  # a different detector per weights file
    variants = {v.name: v for v in build_variants(FusionConfig(), EvalConfig(), weights)}
    assert variants["fcooper"].fusion.align == "points" and variants["fcooper"].weights == "fcooper"
    assert variants["coff_y3"].weights == "coff" and variants["fcooper_s1"].weights == "fcooper"
    assert variants["late"].weights == "ego"
    assert context["protocol"] == "per-method" and context["weights"]["fcooper"]["align"] == "points"
    forced, _ = load_weight_set("per-method", weights_dir=tmp_path, align="features")
    assert set(forced.align.values()) == {"features"}


def test_an_optional_method_runs_only_where_its_weights_are_found(tmp_path):
    from coff.fusion.pipeline import METHODS, OPTIONAL_METHODS

    for k, name in enumerate(sorted({METHOD_WEIGHTS[m] for m in METHODS})):
        _save(tmp_path / name, "features", k)
    without, _ = load_weight_set("per-method", weights_dir=tmp_path)
    names = [v.name for v in build_variants(FusionConfig(), EvalConfig(), without) if v.group == "main"]
    assert names == list(METHODS) and not set(OPTIONAL_METHODS) & set(without.method_key)
    _save(tmp_path / "provmax", "features", 99)
    found, _ = load_weight_set("per-method", weights_dir=tmp_path)
    names = [v.name for v in build_variants(FusionConfig(), EvalConfig(), found) if v.group == "main"]
    assert names == [*METHODS, "provmax"] and found.key("provmax") == "provmax"
    paper, _ = load_weight_set("paper", weights=tmp_path / "fcooper", trained_weights="none")
    assert "provmax" not in [v.name for v in build_variants(FusionConfig(), EvalConfig(), paper)]


def test_paper_protocol_runs_one_extractor_for_every_method(tmp_path):
    _save(tmp_path / "one", "points", 0)
    _save(tmp_path / "trained", "points", 1)
    weights, _ = load_weight_set("paper", weights=tmp_path / "one", trained_weights=tmp_path / "trained")
    assert {weights.key(m) for m in ("ego", "late", "early", "fcooper", "coff")} == {"default"}
    assert weights.key("coff_trained") == "trained"
    without, _ = load_weight_set("paper", weights=tmp_path / "one", trained_weights="none")
    assert "coff_trained" not in without.method_key
    with pytest.raises(ValueError, match="protocol"):
        load_weight_set("best-of")


def test_broadcast_runs_what_a_vehicle_runs_with_equal_budgets_and_the_nodes_message(tmp_path):
    import argparse

    from coff.eval.commands import _configs
    from coff.fusion.pipeline import BROADCAST_METHOD_WEIGHTS, OPTIONAL_METHODS
    import yaml

    from coff.model.detector import resolve_weights
    from coff.v2v.share import BROADCAST_MESSAGE, BROADCAST_WEIGHTS

    names = sorted(set(BROADCAST_METHOD_WEIGHTS.values()))
    for k, name in enumerate(names):
        _save(tmp_path / name, "features", k)
    weights, context = load_weight_set("broadcast", weights_dir=tmp_path)
    assert context["protocol"] == "broadcast"
    assert {m: weights.key(m) for m in BROADCAST_METHOD_WEIGHTS} == BROADCAST_METHOD_WEIGHTS
    assert BROADCAST_WEIGHTS["ego"] == BROADCAST_METHOD_WEIGHTS["late"]  # the nodes' late fusion: the same ego
    # the shipped files: one budget for every method, a codec exactly where a map is sent, the 360-degree grid
    budgets = set()
    for method, name in BROADCAST_METHOD_WEIGHTS.items():
        if method in OPTIONAL_METHODS and not resolve_weights(name)[0].is_file():
            continue  # an optional method that ships no weights (coff eval leaves it out)
        cfg = yaml.safe_load(resolve_weights(name)[1].read_text())
        budgets.add(cfg["train"]["total_steps"])
        assert cfg["model"]["grid"]["x_range"] == [-70.4, 70.4], name
        assert bool(cfg["model"].get("wire_channels")) == (method not in ("ego", "late", "early")), name
    assert len(budgets) == 1
    args = argparse.Namespace(min_points=1, protocol="broadcast", message="", link_mbps=None, link_delay_ms=0.0,
                              link_loss=0.0, link_budget_ms=60.0)
    assert _configs(args)[1].message == _configs(argparse.Namespace(**{**vars(args), "message": BROADCAST_MESSAGE,
                                                                        "protocol": "per-method"}))[1].message != ""
    assert _configs(argparse.Namespace(**{**vars(args), "protocol": "per-method"}))[1].message == ""
