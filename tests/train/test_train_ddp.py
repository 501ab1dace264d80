"""DDP on CPU (gloo, 2 processes): the data is sharded and both ranks end with identical weights."""
import json
import socket

import torch
from safetensors.torch import load_file, save_file

from coff.model.config import TrainConfig
from coff.train.distributed import spawn_local
from coff.train.synthetic import synthetic_frames, tiny_model_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, out: str, frames, model_cfg, train_cfg) -> None:
    from coff.train.loop import train

    torch.set_num_threads(1)
    result = train(model_cfg, train_cfg, frames, out, fusion="fcooper", device="cpu", progress=False)
    save_file({k: v.contiguous() for k, v in result.detector.state_dict().items()}, f"{out}/rank{rank}.safetensors")
    with open(f"{out}/rank{rank}.json", "w") as f:
        json.dump(result.seen, f)


def test_two_process_gloo_training(tmp_path):
    frames = synthetic_frames(8, seed=5, points_per_box=100, ground_points=1000)
    train_cfg = TrainConfig(batch_size=1, steps=4, lr=3e-3, val_every=0, ckpt_every=100, log_every=1, seed=1)
    spawn_local(_worker, 2, _free_port(), out=str(tmp_path), frames=frames, model_cfg=tiny_model_config(),
                train_cfg=train_cfg)
    w0, w1 = (load_file(str(tmp_path / f"rank{r}.safetensors")) for r in (0, 1))
    assert w0.keys() == w1.keys()
    for key in w0:
        assert torch.equal(w0[key], w1[key]), key
    saved = load_file(str(tmp_path / "model.safetensors"))  # rank 0's checkpoint = the common model
    assert all(torch.equal(saved[k], w0[k]) for k in w0)
    init = tiny_model_config()
    torch.manual_seed(1)
    from coff.model.detector import CooperativeDetector
    fresh = CooperativeDetector(init).state_dict()
    assert not torch.equal(fresh["anchor_head.conv_reg.weight"], w0["anchor_head.conv_reg.weight"])  # it trained
    seen0, seen1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert len(seen0) == len(seen1) == 4  # 4 steps of batch 1 per rank
    assert set(seen0).isdisjoint(seen1)  # sharded: no frame trained twice in the epoch
    assert len(set(seen0) | set(seen1)) == 8
