"""Regenerate tests/model/data/regression.safetensors (only after an intended behaviour change).

    .venv/bin/python tests/model/make_regression.py

It stores a seed-0 tiny detector's weights, fixed input clouds and the outputs of encode_batch,
head and decode; test_model_regression.py reloads the weights and inputs and compares outputs.
"""
from pathlib import Path

import torch
from safetensors.torch import save_file

from coff.model.detector import CooperativeDetector
from coff.train.synthetic import synthetic_frames, tiny_model_config

PATH = Path(__file__).parent / "data" / "regression.safetensors"


def regression_inputs() -> tuple[CooperativeDetector, list[torch.Tensor]]:
    torch.manual_seed(0)
    det = CooperativeDetector(tiny_model_config(pfn_channels=8, block1_channels=16, block2_channels=32, up_channels=16, channels=32)).eval()
    frame = synthetic_frames(1, seed=11, points_per_box=100, ground_points=800)[0]
    return det, [torch.from_numpy(a.points) for a in frame.agents]


def compute_outputs(det: CooperativeDetector, clouds: list[torch.Tensor]) -> dict[str, torch.Tensor]:
    with torch.no_grad():
        maps = det.encode_batch(clouds)
        out = det.head(maps)
        dets = det.decode(out, score_threshold=0.0, max_boxes=20, pre_nms=100)
    return {"out.maps": maps, "out.cls": out.cls, "out.reg": out.reg, "out.dir": out.dir,
            "out.boxes0": torch.from_numpy(dets[0].boxes).float(), "out.scores0": torch.from_numpy(dets[0].scores).float()}


def main() -> None:
    det, clouds = regression_inputs()
    tensors = {f"weights.{k}": v.contiguous() for k, v in det.state_dict().items()}
    tensors.update({f"in.cloud{i}": c for i, c in enumerate(clouds)})
    tensors.update(compute_outputs(det, clouds))
    PATH.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(PATH))
    print(f"wrote {PATH} ({PATH.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
