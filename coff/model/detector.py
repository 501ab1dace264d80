"""The cooperative detector: points -> shared 128-channel BEV map; fused map -> boxes.

Fusion happens between :meth:`CooperativeDetector.encode_batch` and
:meth:`CooperativeDetector.head` (coff.fusion), so one detector class serves every fusion method;
``ModelConfig.split`` decides whether the RPN runs before fusion (in ``encode``) or after it (in ``head``).
"""
from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
from pathlib import Path

import numpy as np
import torch
import yaml
from torch import Tensor, nn

from coff.data.types import Detections
from coff.geometry.grid import BEVGrid
from coff.model.backbone import BEVBackbone, ExtractorBlock1, MultiScaleBlocks, PillarExtractor
from coff.model.codec import ChannelCodec
from coff.model.config import ModelConfig
from coff.model.encoder import PillarEncoder
from coff.model.head import MAX_BOXES, PRE_NMS, AnchorHead, HeadOutput
from coff.model.provenance import ProvenanceAdapter
from coff.model.voxelize import PillarVoxelizer
from coff.model.weights import load_tensors, read_tensors

__all__ = ["CooperativeDetector", "HeadOutput", "load_detector", "WEIGHTS_DIR"]

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
# "default" is the F-Cooper (maxout) detector trained with aligned points (docs/training.md).
WEIGHT_ALIASES = {"default": "fcooper"}


class CooperativeDetector(nn.Module):
    """PointPillars-style detector whose backbone output is the map agents exchange."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.voxelizer = PillarVoxelizer(cfg.grid, cfg.max_points_per_pillar, cfg.absolute_xy, cfg.point_axes)
        self.encoder = PillarEncoder(cfg.grid, cfg.pfn_channels, cfg.bn_momentum)
        self.rpn: MultiScaleBlocks | None = None
        if cfg.split == "backbone":
            self.backbone = BEVBackbone(self.encoder.out_channels, cfg.block1_channels, cfg.block1_layers,
                                        cfg.block2_channels, cfg.block2_layers, cfg.up_channels, cfg.channels,
                                        cfg.grid.stride, cfg.occupancy_dilation, cfg.bn_momentum)
        else:  # "extractor": the exchanged map is the extractor's; the RPN runs on the fused map
            extractor = PillarExtractor(self.encoder.out_channels, cfg.extractor_channels, cfg.extractor_layers,
                                        cfg.channels, cfg.grid.stride, cfg.occupancy_dilation, cfg.bn_momentum)
            self.rpn = MultiScaleBlocks(extractor.out_channels, 1, cfg.block1_channels, cfg.block1_layers,
                                        cfg.block2_channels, cfg.block2_layers, cfg.up_channels, cfg.channels,
                                        cfg.bn_momentum)
            self.backbone = extractor
            if cfg.split == "block1":  # the RPN's first block runs before fusion, in each agent's own frame
                self.backbone = ExtractorBlock1(extractor, self.rpn.block1, cfg.block1_channels)
                self.rpn.block1 = nn.Identity()
        self.map_channels = self.backbone.out_channels  # the exchanged map's channels
        self.codec = ChannelCodec(self.map_channels, cfg.wire_channels) if cfg.wire_channels else None
        # provmax's learned correction of the max (coff.fusion.provenance); None for every other method
        self.provenance = (ProvenanceAdapter(self.map_channels, cfg.provenance_hidden) if cfg.provenance_hidden
                           else None)
        head_in = self.rpn.out_channels if self.rpn is not None else self.backbone.out_channels
        self.anchor_head = AnchorHead(head_in, cfg)
        self.weights_version = "init"  # set by load_detector to the weights file's hash

    @property
    def device(self) -> torch.device:
        return self.anchor_head.conv_cls.weight.device

    def encode(self, points: Tensor) -> Tensor:
        """(N,4) float32 sensor-frame points -> (128, H, W) shared feature map, background 0."""
        return self.encode_batch([points])[0]

    def encode_batch(self, points_list: list[Tensor]) -> Tensor:
        """B point clouds -> (B, 128, H, W), voxelised and run through the backbone together."""
        points_list = [torch.as_tensor(np.asarray(p) if not isinstance(p, Tensor) else p).to(self.device)
                       for p in points_list]
        pillars = self.voxelizer(points_list)
        pseudo_image = self.encoder(pillars)  # (B, C_pfn, ny, nx)
        return self.backbone(pseudo_image, pillars.occupied)  # (B, C, H, W)

    def over_the_wire(self, sender_maps: Tensor) -> Tensor:
        """(K, C, H, W) sender maps as a receiver gets them back: through the codec when there is one."""
        return sender_maps if self.codec is None else self.codec(sender_maps)

    def head(self, fused: Tensor) -> HeadOutput:
        """fused (B, 128, H, W) -> raw head maps (through the RPN first with split "extractor")."""
        if self.rpn is not None:
            fused = self.rpn(fused)  # (B, 128, H, W)
        return self.anchor_head(fused)

    def forward(self, points_list: list[Tensor]) -> HeadOutput:
        """Ego-only detection (no fusion): points -> head maps."""
        return self.head(self.encode_batch(points_list))

    def loss(self, out: HeadOutput, gt_boxes: list[Tensor], gt_weights: list[Tensor] | None = None
             ) -> dict[str, Tensor]:
        """gt_boxes: per-sample (M,7) boxes in the receiver frame; gt_weights: their (M,) loss weights
        (None: 1).  Returns {'total','cls','reg','dir'}."""
        return self.anchor_head.loss(out, [torch.as_tensor(np.asarray(g) if not isinstance(g, Tensor) else g)
                                           for g in gt_boxes], gt_weights)

    def decode(self, out: HeadOutput, score_threshold: float = 0.1, nms_iou: float = 0.15,
               max_boxes: int = MAX_BOXES, pre_nms: int = PRE_NMS) -> list[Detections]:
        """Head maps -> per-sample Detections in the sensor frame (centres inside the grid)."""
        return self.anchor_head.decode(out, score_threshold, nms_iou, max_boxes, pre_nms)

    @property
    def model_id(self) -> str:
        """Stable hash of the model config + weights version string."""
        return _model_id(json.dumps(self.cfg.to_dict(), sort_keys=True), self.weights_version)


@functools.lru_cache(maxsize=64)
def _model_id(config_json: str, weights_version: str) -> str:
    # Every message names its model: the YAML text the hash is defined on took 2 ms to emit, so it is
    # made once per config (a config changed in place gives another JSON key).
    config = json.loads(config_json)
    text = yaml.safe_dump(config, sort_keys=True) + weights_version
    return f"{config['name']}-{hashlib.sha256(text.encode()).hexdigest()[:12]}"


def weights_hash(path: str | Path) -> str:
    """Short sha256 of a weights file: the weights' version in :attr:`model_id`."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def resolve_weights(path_or_name: str | Path) -> tuple[Path, Path]:
    """A shipped name, a checkpoint dir or a .safetensors file -> (weights, config yaml)."""
    path = Path(path_or_name)
    name = WEIGHT_ALIASES.get(str(path_or_name), str(path_or_name))
    shipped = WEIGHTS_DIR / f"{name}.safetensors"
    if path.parent == Path(".") and not path.suffix and shipped.is_file():
        return shipped, shipped.with_suffix(".yaml")  # a shipped name wins over a same-named folder (./coff)
    if path.is_dir():
        return path / "model.safetensors", path / "config.yaml"
    if path.suffix == ".safetensors":
        beside = path.with_suffix(".yaml")
        return path, beside if beside.is_file() else path.parent / "config.yaml"
    return shipped, shipped.with_suffix(".yaml")


def trained_fusion(path_or_name: str | Path) -> dict:
    """The ``fusion:`` section saved beside the weights (what was trained in the loop; {} if none)."""
    _, config = resolve_weights(path_or_name)
    if not config.is_file():
        raise FileNotFoundError(f"detector config not found beside the weights: {config}")
    doc = yaml.safe_load(config.read_text()) or {}
    return dict(doc.get("fusion") or {}) if isinstance(doc, dict) else {}


def load_detector(path_or_name: str | Path = "default", device: str | torch.device = "cpu",
                  grid: BEVGrid | None = None, backend: str | None = None) -> CooperativeDetector:
    """Shipped weights by name (coff/weights/<name>.*, "default" = "fcooper") or a checkpoint; eval mode.

    The file is checked against the ``weights_sha256`` of its YAML (:mod:`coff.model.weights`).
    ``grid`` runs the weights on another grid than the one they were trained on: convolutions do not
    care about the canvas (the anchors follow the grid), but inputs outside the trained range may.
    ``backend`` runs the dense parts for inference on ONNX Runtime or OpenVINO (:func:`coff.model.runtime.accelerate`;
    default :func:`coff.model.runtime.default_backend`, eager torch unless a command set its ``--backend``).
    """
    weights, config = resolve_weights(path_or_name)
    if not weights.is_file():
        raise FileNotFoundError(f"detector weights not found: {weights} (from {path_or_name!r})")
    if not config.is_file():
        raise FileNotFoundError(f"detector config not found beside the weights: {config}")
    cfg = ModelConfig.from_yaml(config)
    detector = CooperativeDetector(cfg if grid is None else dataclasses.replace(cfg, grid=grid))
    load_tensors(detector, read_tensors(weights, config), config)
    detector.weights_version = weights_hash(weights)
    from coff.model.runtime import accelerate

    return accelerate(detector.to(device).eval(), backend)
