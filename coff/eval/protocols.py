"""Evaluation protocols: which trained detector runs each fusion method.

``per-method`` (default): every method runs on weights trained with its own fusion in the loop,
shipped as ``coff/weights/<method>.safetensors`` (late fusion runs on the ego weights: each agent
detects alone).  ``paper``: the CoFF paper's protocol, one extractor trained once (with maxout)
and every fusion applied at inference.  Each detector runs with the sender alignment it was
trained with (its config's ``fusion.align``) unless one is forced.
"""
from __future__ import annotations

from pathlib import Path

from coff.eval.experiments import WeightSet, paper_weights
from coff.fusion.pipeline import METHOD_WEIGHTS, trained_alignment
from coff.model.detector import load_detector

PROTOCOLS = ("per-method", "paper")
PAPER_WEIGHTS = "fcooper"  # the paper protocol's one extractor: maxout-trained


def weights_path(name: str, weights_dir: Path | None) -> str | Path:
    """A shipped name, or ``weights_dir/name`` (a run folder or ``name.safetensors`` there)."""
    if weights_dir is None:
        return name
    folder = Path(weights_dir) / name
    return folder if folder.is_dir() else Path(weights_dir) / f"{name}.safetensors"


def load_weight_set(protocol: str = "per-method", weights: str | Path = PAPER_WEIGHTS,
                    trained_weights: str | Path | None = None, weights_dir: Path | None = None,
                    device: str = "cpu", align: str | None = None) -> tuple[WeightSet, dict]:
    """The detectors of ``protocol`` and a description of them for metrics.json."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"--protocol must be one of {PROTOCOLS}, got {protocol!r}")
    if protocol == "paper":
        sources = {"default": weights}
        if trained_weights not in (None, "none"):
            sources["trained"] = trained_weights
    else:
        sources, method_key = {}, {}
        for method, name in METHOD_WEIGHTS.items():
            source = weights_path(name, weights_dir)
            # Methods whose weights are the same file share one detector (encoded once per frame).
            same = next((k for k, v in sources.items() if Path(v).resolve() == Path(source).resolve()), None)
            if same is None:
                sources[name] = source
            method_key[method] = same or name
    detectors = {key: load_detector(src, device=device) for key, src in sources.items()}
    aligns = {key: align or trained_alignment(src) for key, src in sources.items()}
    if protocol == "paper":
        weight_set = paper_weights(detectors["default"], detectors.get("trained"))
        weight_set.align = aligns
    else:
        weight_set = WeightSet(detectors, method_key, aligns, protocol)
    context = {"protocol": protocol,
               "weights": {key: {"source": str(src), "model_id": detectors[key].model_id, "align": aligns[key],
                                 "split": detectors[key].cfg.split} for key, src in sources.items()},
               "method_weights": weight_set.method_key}
    return weight_set, context
