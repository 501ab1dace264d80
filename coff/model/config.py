"""Dataclass configs of the detector and of training, loadable from one YAML file.

A config file has two sections, ``model:`` and ``train:`` (coff/configs/default.yaml); the
checkpoint's ``config.yaml`` has the same layout.  Unknown keys raise a DataError naming the file
and the key, so a typo never silently falls back to a default.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from coff.data.errors import DataError, build_dataclass
from coff.geometry.grid import BEVGrid
from coff.model.voxelize import POINT_AXES

SPLITS = ("backbone", "extractor", "block1")
DEFAULT_CONFIG_PATH = Path(__file__).resolve().parent.parent / "configs" / "default.yaml"


CONFIG_SECTIONS = ("model", "train", "fusion", "method", "weights_sha256")  # top-level keys of a config file

@dataclass
class ModelConfig:
    """Pillar encoder, 2-D backbone and anchor head; ``grid`` fixes every map shape."""

    grid: BEVGrid = field(default_factory=BEVGrid)
    # Where the network is cut for exchange (docs/model.md): "backbone" = the whole 2-D backbone runs
    # before fusion and a 1x1 head after it; "extractor" = the paper's VoxelNet split, an extractor
    # before fusion and an RPN (block1/block2/up_channels below) on the fused map; "block1" = the same
    # layers cut one block later (the RPN's block1 before fusion: a block1_channels map is exchanged).
    split: str = "backbone"
    extractor_channels: int = 64  # split "extractor": width of the extractor's 3x3 convs
    extractor_layers: int = 1  # split "extractor": 3x3 convs after the strided one
    absolute_xy: bool = True  # pillar features carry the points' absolute x, y (PointPillars); False zeroes them
    # the axes of the pillar features' x, y vectors: "sensor" (PointPillars) or "polar" (along and across each
    # point's range direction: the features do not turn with the sensor, so a warped map reads as a turned one)
    point_axes: str = "sensor"
    max_points_per_pillar: int = 32  # first-N points of a pillar in input order (deterministic)
    pfn_channels: int = 32
    block1_channels: int = 64  # stride-2 block at map resolution
    block1_layers: int = 2  # 3x3 convs after the strided one
    block2_channels: int = 128  # stride-4 block, upsampled back to the map
    block2_layers: int = 2
    up_channels: int = 64  # block2 after its transposed-conv upsampling
    channels: int = 128  # the shared map's channels (what the wire carries without a codec)
    # learned 1x1 channel codec of the wire (coff.model.codec): senders send this many values per cell,
    # trained in the loop; None sends the full ``channels``
    wire_channels: int | None = None
    # hidden width of the provmax fusion's learned per-cell correction (coff.model.provenance); None: no
    # such module (every other method)
    provenance_hidden: int | None = None
    bn_momentum: float = 0.1  # BatchNorm running-stat update (short CPU runs need the fast 0.1)
    occupancy_dilation: int = 3  # max-pool kernel (map cells) of the non-empty-pillar mask
    anchor_size: tuple[float, float, float] = (3.9, 1.6, 1.56)  # l, w, h of a car
    anchor_z: float = -1.0  # car centre in the sensor frame: LiDAR ~1.8 m above the ground
    anchor_rotations: tuple[float, ...] = (0.0, math.pi / 2)
    pos_iou: float = 0.6
    neg_iou: float = 0.45
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    smooth_l1_beta: float = 1.0 / 9.0
    cls_weight: float = 1.0
    reg_weight: float = 2.0
    dir_weight: float = 0.2
    dir_offset: float = math.pi / 4  # direction bins split at this yaw (away from 0 and 90 deg)
    name: str = "pillars"

    def __post_init__(self):
        if isinstance(self.grid, dict):
            self.grid = BEVGrid(**{k: tuple(v) if isinstance(v, list) else v for k, v in self.grid.items()})
        self.anchor_size = tuple(float(v) for v in self.anchor_size)
        self.anchor_rotations = tuple(float(v) for v in self.anchor_rotations)
        if len(self.anchor_size) != 3:
            raise ValueError("ModelConfig.anchor_size must be (l, w, h)")
        if not 0 < self.neg_iou <= self.pos_iou <= 1:
            raise ValueError("ModelConfig: need 0 < neg_iou <= pos_iou <= 1")
        if self.point_axes not in POINT_AXES:
            raise ValueError(f"ModelConfig.point_axes must be one of {POINT_AXES}, got {self.point_axes!r}")
        if self.split not in SPLITS:
            raise ValueError(f"ModelConfig.split must be one of {SPLITS}, got {self.split!r}")
        sent = self.block1_channels if self.split == "block1" else self.channels  # the exchanged map's channels
        if self.wire_channels is not None and not 1 <= self.wire_channels <= sent:
            raise ValueError(f"ModelConfig.wire_channels must be in [1, {sent}] (the exchanged map's channels) "
                             f"(or null: no codec), got {self.wire_channels!r}")
        if self.provenance_hidden is not None and self.provenance_hidden < 1:
            raise ValueError(f"ModelConfig.provenance_hidden must be >= 1 (or null: no provmax module), "
                             f"got {self.provenance_hidden!r}")
        if self.occupancy_dilation < 1 or self.occupancy_dilation % 2 == 0:
            raise ValueError("ModelConfig.occupancy_dilation must be an odd number >= 1")

    @property
    def num_anchors_per_cell(self) -> int:
        return len(self.anchor_rotations)

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["grid"] = self.grid.to_dict()
        out["anchor_size"] = list(self.anchor_size)
        out["anchor_rotations"] = list(self.anchor_rotations)
        if self.wire_channels is None:  # absent, as in every config written before the codec: same model_id
            del out["wire_channels"]
        if self.provenance_hidden is None:  # absent from every other method's config: the same model_id
            del out["provenance_hidden"]
        return out

    @classmethod
    def from_dict(cls, data: dict, path: str | Path = "<dict>") -> "ModelConfig":
        data = dict(data)
        if "grid" in data:
            data["grid"] = _build(BEVGrid, data["grid"] or {}, path, "model.grid")
        return _build(cls, data, path, "model")

    @classmethod
    def from_yaml(cls, path: str | Path) -> "ModelConfig":
        """Read the ``model:`` section of a config file (or the whole file if it has none)."""
        doc = _read_yaml(path)
        if "model" in doc:
            return cls.from_dict(doc["model"] or {}, path)
        return cls.from_dict({} if "train" in doc else doc, path)

    def to_yaml(self, path: str | Path) -> None:
        _write_yaml(path, {"model": self.to_dict()})


TRAIN_PRECISIONS = ("fp32", "bf16")


@dataclass
class TrainConfig:
    """Optimiser, schedule, batching, augmentation and checkpointing of one training run."""

    batch_size: int = 2  # frames per step and per process
    epochs: int = 20
    steps: int | None = None  # total optimiser steps; overrides epochs when set
    lr: float = 2e-3  # OneCycle peak
    weight_decay: float = 0.01
    schedule: str = "onecycle"  # or "cosine"
    pct_start: float = 0.4  # OneCycle warm-up share
    grad_clip: float = 10.0
    seed: int = 0
    augment: bool = True
    min_points: int = 1  # GT boxes kept for training need this many points (any agent; receiver for ego)
    # loss weight of the cars only a sender sees (no receiver point, >= min_points in a sender's cloud): the
    # cells where feature fusion loses to late fusion (docs/benchmarks.md); 1 weighs every car alike
    sender_only_weight: float = 1.0
    max_senders: int | None = None
    val_every: int = 500  # steps; 0 disables validation
    val_frames: int = 50  # validation frames used each time (first N)
    ckpt_every: int = 200  # steps
    ckpt_minutes: float = 5.0  # also checkpoint when this much wall time passed since the last one; 0 disables
    log_every: int = 10  # steps between metrics.jsonl rows
    num_workers: int = 0  # DataLoader workers (reading + augmentation)
    # realism augmentations for sim-to-real (applied only with augment; 0 leaves them off)
    point_drop: float = 0.0  # each agent loses a random share in [0, point_drop] of its points
    intensity_jitter: float = 0.0  # sigma of the log intensity gain (per agent) and noise (per point: sigma/2)
    gt_sampling: int = 0  # objects pasted per frame by GT sampling (SECOND copy-paste)
    gt_bank_frames: int = 200  # training frames, evenly spaced over the set, the GT-sampling bank is cut from
    # each sender's sensor frame turns by its own uniform angle in [-d, d] degrees (world and GT unchanged;
    # coff.data.augment.rotate_senders), so the RPN learns warped maps at every relative heading
    sender_rotation_deg: float = 0.0
    # every agent's frame turns by one uniform angle in [-d, d] degrees (the world stays): 180 covers the
    # whole ring of a 360-degree grid; 45 was the front crop's (a car turned behind the sensor leaves it)
    rotation_deg: float = 180.0
    cache_gb: float = 0.0  # keep read frames in memory up to this many GB of points (0: read every time)
    # top-level detector modules kept as they are (weights and BatchNorm statistics), e.g. the extractor
    # (voxelizer, encoder, backbone) while a wire codec and the RPN learn
    freeze: tuple[str, ...] = ()
    codec_pca_frames: int = 16  # training frames whose maps a fresh codec's PCA start is fitted on
    # "bf16": encode, fusion, RPN and head run under torch.autocast in bfloat16 (weights, optimiser,
    # gradients and the loss stay fp32): ~1.6x fewer ms per step on a CPU with AVX512-BF16 or AMX, and on
    # CUDA; on a CPU without them bfloat16 is emulated and slower (coff train warns). Evaluation is fp32.
    precision: str = "fp32"
    # records, written by the loop into the run's config.yaml: what the run started from, and the
    # optimiser steps of its whole history (the init's total plus this run's), so budgets compare
    init: str | None = None
    total_steps: int | None = None

    def __post_init__(self):
        if self.schedule not in ("onecycle", "cosine"):
            raise ValueError(f"TrainConfig.schedule must be 'onecycle' or 'cosine', got {self.schedule!r}")
        if self.precision not in TRAIN_PRECISIONS:
            raise ValueError(f"TrainConfig.precision must be one of {TRAIN_PRECISIONS}, got {self.precision!r}")
        for name, low in (("batch_size", 1), ("epochs", 1), ("ckpt_every", 1), ("log_every", 1),
                          ("val_every", 0), ("val_frames", 0), ("num_workers", 0), ("min_points", 0),
                          ("gt_sampling", 0), ("gt_bank_frames", 1)):
            if getattr(self, name) < low:
                raise ValueError(f"TrainConfig.{name} must be >= {low}, got {getattr(self, name)!r}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"TrainConfig.steps must be >= 1 (or null: train for epochs), got {self.steps!r}")
        if self.max_senders is not None and self.max_senders < 0:
            raise ValueError(f"TrainConfig.max_senders must be >= 0 (or null: all), got {self.max_senders!r}")
        if not (math.isfinite(self.sender_only_weight) and self.sender_only_weight > 0):
            raise ValueError(f"TrainConfig.sender_only_weight must be a finite number > 0 (1: every car alike), "
                             f"got {self.sender_only_weight!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"TrainConfig.lr must be a finite number > 0, got {self.lr!r}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"TrainConfig.weight_decay must be a finite number >= 0, got {self.weight_decay!r}")
        if not self.grad_clip > 0:  # inf is allowed: no clipping
            raise ValueError(f"TrainConfig.grad_clip must be > 0, got {self.grad_clip!r}")
        if not 0 < self.pct_start < 1:
            raise ValueError(f"TrainConfig.pct_start must be in (0, 1), got {self.pct_start!r}")
        if not 0 <= self.point_drop <= 0.9:  # also rejects NaN
            raise ValueError(f"TrainConfig.point_drop must be a share in [0, 0.9] (0: off), got {self.point_drop!r}")
        if not (math.isfinite(self.intensity_jitter) and self.intensity_jitter >= 0):
            raise ValueError(f"TrainConfig.intensity_jitter must be a finite number >= 0 (0: off), "
                             f"got {self.intensity_jitter!r}")
        if not 0 <= self.sender_rotation_deg <= 180:  # also rejects NaN
            raise ValueError(f"TrainConfig.sender_rotation_deg must be in [0, 180] (0: off), "
                             f"got {self.sender_rotation_deg!r}")
        if not 0 <= self.rotation_deg <= 180:  # also rejects NaN
            raise ValueError(f"TrainConfig.rotation_deg must be in [0, 180], got {self.rotation_deg!r}")
        if not (math.isfinite(self.cache_gb) and self.cache_gb >= 0):
            raise ValueError(f"TrainConfig.cache_gb must be a finite number >= 0 (0: no cache), got {self.cache_gb!r}")
        if not (math.isfinite(self.ckpt_minutes) and self.ckpt_minutes >= 0):
            raise ValueError(f"TrainConfig.ckpt_minutes must be a finite number >= 0 (0: no wall-time "
                             f"checkpoints), got {self.ckpt_minutes!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict, path: str | Path = "<dict>") -> "TrainConfig":
        return _build(cls, data, path, "train")

    @classmethod
    def from_yaml(cls, path: str | Path) -> "TrainConfig":
        """Read the ``train:`` section of a config file (defaults if it has none)."""
        doc = _read_yaml(path)
        return cls.from_dict(doc.get("train") or {}, path)


def load_config(path: str | Path = DEFAULT_CONFIG_PATH) -> tuple[ModelConfig, TrainConfig]:
    """Both sections of a config file; unknown top-level sections are an error.

    A ``fusion:`` section is allowed and left to coff.fusion.config.FusionConfig.
    """
    doc = _read_yaml(path)
    for key in doc:
        if key not in CONFIG_SECTIONS:
            raise DataError(path, key, f"unknown section (expected one of {', '.join(CONFIG_SECTIONS)})")
    return ModelConfig.from_dict(doc.get("model") or {}, path), TrainConfig.from_dict(doc.get("train") or {}, path)


def save_config(path: str | Path, model_cfg: ModelConfig, train_cfg: TrainConfig | None = None,
                fusion: dict | None = None, method: str | None = None, weights_sha256: str | None = None) -> None:
    """Write the config beside a checkpoint so evaluation reloads exactly what was trained.

    ``fusion`` (a FusionConfig as a dict) and ``method`` (the fusion trained in the loop) let
    evaluation run a method's weights with the alignment and constants they were trained with.
    """
    doc: dict[str, Any] = {"model": model_cfg.to_dict()}
    if train_cfg is not None:
        doc["train"] = train_cfg.to_dict()
    if fusion is not None:
        doc["fusion"] = fusion
    if method is not None:
        doc["method"] = method
    if weights_sha256 is not None:
        doc["weights_sha256"] = weights_sha256  # coff.model.weights refuses a file with another sum
    _write_yaml(path, doc)


def _build(cls, data: dict, path, section: str):
    if isinstance(data, dict):  # YAML lists -> the tuples the frozen configs hold
        data = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
    return build_dataclass(cls, data, path, section)


def _read_yaml(path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        with open(path) as f:
            doc = yaml.safe_load(f) or {}
    except yaml.YAMLError as err:
        raise DataError(path, None, f"invalid yaml: {err}") from err
    if not isinstance(doc, dict):
        raise DataError(path, None, "config must be a YAML mapping")
    return doc


def _write_yaml(path, doc: dict) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        yaml.safe_dump(doc, f, sort_keys=False)
