"""Evaluation protocols: which trained detector runs each fusion method, and every variant they run.

``per-method`` (default): every method runs on weights trained with its own fusion in the loop,
shipped as ``coff/weights/<method>.safetensors`` (late fusion runs on the ego weights: each agent
detects alone), fed the senders' whole maps.  ``broadcast``: the same weights
(:data:`coff.fusion.pipeline.BROADCAST_METHOD_WEIGHTS`), fed by default the V2V nodes' message
(``coff.v2v.share.BROADCAST_MESSAGE``).  ``paper``: the CoFF paper's protocol, one extractor trained
once (with maxout) and every fusion applied at inference, scored in the paper's front region.
Each detector runs with the sender alignment it was trained with (its config's ``fusion.align``)
unless one is forced.  :func:`build_variants` lists the methods (:data:`coff.fusion.pipeline.METHODS`)
and the studies' variants of CoFF.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from coff.eval.records import PROTOCOLS, EvalConfig, Variant
from coff.fusion.config import S_MODES, FusionConfig
from coff.fusion.pipeline import BROADCAST_METHOD_WEIGHTS, METHOD_WEIGHTS, METHODS, OPTIONAL_METHODS, trained_alignment
from coff.geometry.grid import BEVGrid
from coff.model.detector import load_detector, resolve_weights

TRAINED = "coff_trained"  # the paper protocol's extra column: CoFF on CoFF-trained weights
X_PARAMS = ("t1", "t2", "c1", "c2", "x_max")  # the X constants the sensitivity study scales
PAPER_WEIGHTS = "fcooper"  # the paper protocol's one extractor: maxout-trained


@dataclass
class WeightSet:
    """The detectors of one evaluation protocol and which of them runs each method.

    ``paper``: one extractor (trained once, with maxout) runs every method, fusion applied at
    inference.  ``per-method``: each method runs on weights trained with its own fusion in the
    loop (late fusion on the ego weights).  ``align`` is each detector's sender alignment.
    """

    detectors: dict[str, object]
    method_key: dict[str, str]  # method -> detector key
    align: dict[str, str] = field(default_factory=dict)  # detector key -> "features" | "points"
    protocol: str = "paper"

    def key(self, method: str) -> str:
        return self.method_key.get(method, self.method_key["fcooper"])

    def fusion_for(self, key: str, fusion_cfg: FusionConfig) -> FusionConfig:
        return dataclasses.replace(fusion_cfg, align=self.align.get(key, fusion_cfg.align))

    @property
    def grid(self) -> BEVGrid:
        return next(iter(self.detectors.values())).cfg.grid


def paper_weights(detector, trained_detector=None, align: str | None = None) -> WeightSet:
    """One detector for every method (+ the optional CoFF-trained column)."""
    detectors = {"default": detector.eval()}
    method_key = {m: "default" for m in METHODS}
    if trained_detector is not None:
        detectors["trained"] = trained_detector.eval()
        method_key[TRAINED] = "trained"
    aligns = {k: align for k in detectors} if align else {}
    return WeightSet(detectors, method_key, aligns, "paper")



def weights_path(name: str, weights_dir: Path | None) -> str | Path:
    """A shipped name, or ``weights_dir/name`` (a run folder or ``name.safetensors`` there)."""
    if weights_dir is None:
        return name
    folder = Path(weights_dir) / name
    return folder if folder.is_dir() else Path(weights_dir) / f"{name}.safetensors"


def weights_found(name: str, weights_dir: Path | None) -> bool:
    """Whether :func:`weights_path` names weights that exist (an optional method runs only then)."""
    return resolve_weights(weights_path(name, weights_dir))[0].is_file()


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
        for method, name in (BROADCAST_METHOD_WEIGHTS if protocol == "broadcast" else METHOD_WEIGHTS).items():
            if method in OPTIONAL_METHODS and not weights_found(name, weights_dir):
                continue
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


def build_variants(fusion_cfg: FusionConfig, cfg: EvalConfig, weights: WeightSet) -> list[Variant]:
    """Every method (+ CoFF-trained in the paper protocol) and every study's variant."""
    def variant(name, method, fusion, **kw) -> Variant:
        key = kw.pop("key", weights.key(method))
        return Variant(name, method, weights.fusion_for(key, fusion), weights=key, **kw)

    optional = [m for m in OPTIONAL_METHODS if m in weights.method_key]  # their weights were found
    variants = [variant(m, m, fusion_cfg) for m in (*METHODS, *optional)]
    if TRAINED in weights.method_key:
        variants.append(variant(TRAINED, "coff", fusion_cfg, key=weights.key(TRAINED), label="CoFF-trained weights"))
    for mode in (m for m in S_MODES if m != fusion_cfg.s_mode):  # the other readings of CoFF's S
        variants.append(variant(f"coff_{mode}", "coff", dataclasses.replace(fusion_cfg, s_mode=mode),
                                group="s_mode", label=f"s_mode={mode}"))
    if cfg.senders_study:
        for n in range(1, max(fusion_cfg.max_senders, 1) + 1):
            for m in ("fcooper", "coff"):
                variants.append(variant(f"{m}_s{n}", m, fusion_cfg, n_senders=n, group="senders", label=f"{n} sender(s)"))
    if cfg.sensitivity:
        variants += _sensitivity_variants(fusion_cfg, cfg, variant)
    return variants


def _sensitivity_variants(fusion_cfg: FusionConfig, cfg: EvalConfig, variant) -> list[Variant]:
    """CoFF with each Y, then with each X constant scaled (one at a time)."""
    out = [variant(f"coff_y{y:g}", "coff", dataclasses.replace(fusion_cfg, y=y), group="y", label=f"Y={y:g}")
           for y in cfg.y_values]
    for name in X_PARAMS:
        for scale in cfg.x_scales:
            value = getattr(fusion_cfg, name) * scale
            try:
                varied = dataclasses.replace(fusion_cfg, **{name: value})
            except ValueError:  # e.g. t1 > t2: not a valid rule, skip that point
                continue
            out.append(variant(f"coff_{name}x{scale:g}", "coff", varied, group="x",
                               label=f"{name}={value:.3g} ({scale:g}x)"))
    return out
