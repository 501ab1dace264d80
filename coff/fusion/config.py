"""FusionConfig: every constant of the fusion strategies, loadable from YAML."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import yaml

from coff.data.errors import DataError, build_dataclass
from coff.model.head import MAX_BOXES, PRE_NMS

S_MODES = ("relative", "mean_l2", "per_channel")
X_SCOPES = ("sender", "cell")
ALIGNMENTS = ("features", "points")
RESAMPLING = ("bilinear", "nearest", "splat")  # coff.fusion.warp.warp_batch
# The paper's X / Y constants, tuned on the paper's network and data: FusionConfig.paper().
PAPER_CONSTANTS = {"t1": 0.15, "t2": 0.30, "c1": 1.2, "c2": 1.5, "x_max": 1.8, "y": 2.0}


@dataclass
class FusionConfig:
    """Constants of CoFF's X / Y rule, sender selection and box-level (late) fusion."""

    # How S is measured (docs/fusion.md, "Which S"): "relative" = the scale-free reading, the mean over
    # the overlap of ||F1 - F2|| / (||F1|| + ||F2||) in [0, 1]; "mean_l2" = the paper's text (mean over
    # overlap cells of the L2 distance between the two feature vectors, one S); "per_channel" = the
    # paper's equation (||F1_c - F2_c||_2 / A_o for each channel c, one S and one X per channel).
    # The defaults are `coff calibrate`'s choice on the simulator's 108 validation frames with the relative
    # S and X required to decide (docs/training/calib_coff_relative.yaml): under the paper's constants
    # (PAPER_CONSTANTS, tuned on another network's feature scale) X is one value for nearly every sender.
    s_mode: str = "relative"
    t1: float = 0.15  # S threshold between the first and second branch of X
    t2: float = 0.4851  # S threshold above which X is constant
    c1: float = 1.2  # X = S / (A_o/A) + c1 when S < t1
    c2: float = 1.2  # X = S / (A_o/A) + c2 when t1 <= S < t2
    x_max: float = 1.5  # X when S >= t2
    y: float = 2.5  # Y, multiplies the whole fused map (coff_noenh uses 1)
    # Where X is measured (docs/fusion.md, "Extension, not the paper's CoFF: X per cell"): "sender" =
    # the paper, one X per sender over its whole overlap; "cell" = an extension, not the paper's CoFF:
    # S and A_o/A in the x_window x x_window cells around each overlap cell, one X per cell.
    x_scope: str = "sender"
    x_window: int = 9  # odd side of the window in map cells (x_scope: cell only)
    # How a sender's view reaches the receiver grid (docs/fusion.md, "Alignment"): "features" warps the
    # map the sender encoded in its own frame; "points" (OpenCOOD's way) has the sender move its points
    # into the receiver frame and encode them there, so no map is rotated or resampled.
    align: str = "features"
    resample: str = "bilinear"  # how a warped map is sampled ("features" alignment only)
    max_senders: int = 3  # senders kept per frame, nearest first
    comm_range_m: float | None = None  # drop senders farther than this from the receiver (None: keep)
    nms_iou: float = 0.15  # rotated-NMS IoU for decoding and for late fusion
    max_boxes: int = MAX_BOXES  # boxes kept per frame after NMS (coff.model.head: why 500)
    pre_nms: int = PRE_NMS  # top-scoring anchors that enter NMS

    def __post_init__(self):
        if self.s_mode not in S_MODES:
            raise ValueError(f"FusionConfig.s_mode must be one of {S_MODES}, got {self.s_mode!r}")
        if not 0 <= self.t1 <= self.t2:
            raise ValueError(f"FusionConfig: need 0 <= t1 <= t2, got t1={self.t1}, t2={self.t2}")
        for name in ("t1", "t2", "c1", "c2", "x_max", "y"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"FusionConfig.{name} must be finite, got {getattr(self, name)}")
        if self.y <= 0 or self.x_max <= 0:
            raise ValueError(f"FusionConfig: y and x_max must be > 0 (they scale feature maps), got y={self.y}, "
                             f"x_max={self.x_max}")
        if self.x_scope not in X_SCOPES:
            raise ValueError(f"FusionConfig.x_scope must be one of {X_SCOPES}, got {self.x_scope!r}")
        if isinstance(self.x_window, bool) or not isinstance(self.x_window, int) or self.x_window < 1 \
                or self.x_window % 2 == 0:
            raise ValueError(f"FusionConfig.x_window must be an odd integer >= 1 (a window centred on the cell), "
                             f"got {self.x_window!r}")
        if self.comm_range_m is not None and not self.comm_range_m > 0:
            raise ValueError(f"FusionConfig.comm_range_m must be > 0 or null, got {self.comm_range_m}")
        if self.max_boxes < 1:
            raise ValueError(f"FusionConfig.max_boxes must be >= 1, got {self.max_boxes}")
        if self.pre_nms < self.max_boxes:
            raise ValueError(f"FusionConfig.pre_nms must be >= max_boxes ({self.max_boxes}), got {self.pre_nms}")
        if self.align not in ALIGNMENTS:
            raise ValueError(f"FusionConfig.align must be one of {ALIGNMENTS}, got {self.align!r}")
        if self.resample not in RESAMPLING:
            raise ValueError(f"FusionConfig.resample must be one of {RESAMPLING}, got {self.resample!r}")
        if self.max_senders < 0:
            raise ValueError("FusionConfig.max_senders must be >= 0")
        if not 0 <= self.nms_iou <= 1:
            raise ValueError("FusionConfig.nms_iou must lie in [0, 1]")

    @classmethod
    def paper(cls, **overrides) -> "FusionConfig":
        """The paper's CoFF: S as its text reads it (mean_l2) and its constants (coff/configs/fusion_paper.yaml)."""
        return cls(**{"s_mode": "mean_l2", **PAPER_CONSTANTS, **overrides})

    @classmethod
    def from_dict(cls, values: dict, source: str = "<dict>") -> "FusionConfig":
        """Build from a mapping; unknown keys raise DataError naming the source and key."""
        return build_dataclass(cls, values, source)

    @classmethod
    def from_yaml(cls, path: str | Path) -> "FusionConfig":
        """Load from a YAML file holding the keys at top level or under ``fusion:``."""
        try:
            with open(path) as fh:
                data = yaml.safe_load(fh) or {}
        except OSError as err:
            raise DataError(path, None, f"cannot read fusion config: {err.strerror or err}") from err
        except yaml.YAMLError as err:
            raise DataError(path, None, f"invalid yaml: {err}") from err
        if not isinstance(data, dict):
            raise DataError(path, None, "expected a mapping of FusionConfig keys")
        if "fusion" in data and isinstance(data["fusion"], dict):
            data = data["fusion"]
        return cls.from_dict(data, source=str(path))

    def to_dict(self) -> dict:
        return asdict(self)

    def to_yaml(self, path: str | Path) -> None:
        with open(path, "w") as fh:
            yaml.safe_dump(self.to_dict(), fh, sort_keys=False)
