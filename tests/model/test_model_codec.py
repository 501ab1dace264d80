"""The wire's channel codec: PCA start, zero background both ways, the sparse path equals the dense one,
and training in the loop moves the codec while a frozen extractor stays as it was."""
import dataclasses

import pytest
import torch

from coff.model.codec import ChannelCodec
from coff.model.config import ModelConfig, TrainConfig
from coff.model.detector import CooperativeDetector
from coff.train.loop import fit_codec, train
from coff.train.synthetic import synthetic_frames, tiny_model_config


def _maps_in_subspace(c_true: int, channels: int = 16, seed: int = 0) -> torch.Tensor:
    """(2, channels, 8, 8) maps whose occupied cells lie in a c_true-dim affine subspace, >= 0."""
    g = torch.Generator().manual_seed(seed)
    basis = torch.randn(c_true, channels, generator=g)
    codes = torch.randn(2 * 64, c_true, generator=g)
    cells = codes @ basis + 40.0  # offset keeps every value positive, so the ReLU changes nothing
    maps = cells.reshape(2, 8, 8, channels).permute(0, 3, 1, 2).contiguous()
    maps[:, :, :3, :] = 0  # background rows
    return maps


def test_pca_start_restores_maps_of_a_low_rank_exactly():
    maps = _maps_in_subspace(4)
    codec = ChannelCodec(16, 4)
    kept = codec.fit_pca(maps)
    assert kept == pytest.approx(1.0, abs=1e-6)
    with torch.no_grad():
        restored = codec(maps)
    assert torch.allclose(restored, maps, atol=1e-3)
    assert (restored[:, :, :3, :] == 0).all()  # background stays exactly zero


def test_pca_keeps_the_top_components_share_and_loses_the_rest():
    maps = _maps_in_subspace(8)
    codec = ChannelCodec(16, 2)
    kept = codec.fit_pca(maps)
    assert 0.1 < kept < 0.95
    with torch.no_grad():
        err = (codec(maps) - maps).square().sum() / (maps - maps[maps != 0].mean()).square()[maps != 0].sum()
    assert err > 0.05  # two of eight directions cannot carry these maps


def test_code_is_zero_off_the_map_and_restore_cells_equals_restore():
    maps = _maps_in_subspace(4)
    codec = ChannelCodec(16, 4)
    codec.fit_pca(maps)
    with torch.no_grad():
        code = codec.compress(maps)  # (2, 4, 8, 8)
        assert (code[:, :, :3, :] == 0).all()
        dense = codec.restore(code)
        cells = code.permute(0, 2, 3, 1).reshape(-1, 4)
        occupied = (cells != 0).any(dim=1)
        sparse = torch.zeros(len(cells), 16)
        sparse[occupied] = codec.restore_cells(cells[occupied])
    assert torch.allclose(sparse.reshape(2, 8, 8, 16).permute(0, 3, 1, 2), dense, atol=1e-6)


def test_one_map_cell_paths_equal_the_dense_convolutions():
    """compress_map / restore_map (the message's path) against compress / restore, channels-last input,
    kept cells without features and a code that is zero in every channel included."""
    maps = _maps_in_subspace(4)
    codec = ChannelCodec(16, 4)
    codec.fit_pca(maps)
    fmap = maps[:1].contiguous(memory_format=torch.channels_last)[0]  # (16, 8, 8), a strided view
    keep = torch.zeros(8, 8, dtype=torch.bool)
    keep[1:6, 2:7] = True  # rows 1-2 of it are background: their code must stay zero
    with torch.no_grad():
        dense_code = codec.compress(fmap[None])[0]
        # inputs near 40: float32 sums of 16 products agree to ~1e-5
        assert torch.allclose(codec.compress_map(fmap, keep), dense_code * keep, atol=1e-4)
        assert torch.allclose(codec.compress_map(fmap), dense_code, atol=1e-4)
        code = dense_code * keep
        code[:, 4, 4] = 0  # an occupied cell whose code did not arrive
        restored = codec.restore_map(code)
        assert torch.allclose(restored, codec.restore(code[None])[0], atol=1e-4)
    assert (restored[:, 4, 4] == 0).all() and (restored[:, ~keep] == 0).all()
    assert (codec.compress_map(fmap, keep)[:, :3] == 0).all()


def test_bad_wire_channels_are_refused():
    with pytest.raises(ValueError, match="wire_channels"):
        ModelConfig(wire_channels=0)
    with pytest.raises(ValueError, match="wire_channels"):
        ModelConfig(channels=64, wire_channels=65)


def test_model_without_codec_keeps_its_config_and_model_id():
    cfg = tiny_model_config()
    assert "wire_channels" not in cfg.to_dict()  # configs written before the codec hash the same
    with_codec = dataclasses.replace(cfg, wire_channels=8)
    assert with_codec.to_dict()["wire_channels"] == 8
    assert CooperativeDetector(cfg).model_id != CooperativeDetector(with_codec).model_id


def test_codec_trains_in_the_loop_while_the_frozen_extractor_stays(tmp_path):
    frames = synthetic_frames(4, seed=5, points_per_box=150, ground_points=1500)
    base = train(tiny_model_config(), TrainConfig(batch_size=2, steps=1, log_every=1, val_every=0, seed=1),
                 frames, tmp_path / "base", fusion="fcooper", device="cpu", progress=False)
    model_cfg = dataclasses.replace(tiny_model_config(), wire_channels=4)
    cfg = TrainConfig(batch_size=2, steps=3, lr=1e-2, log_every=1, val_every=0, seed=1,
                      freeze=("encoder", "backbone"), codec_pca_frames=2)
    run = train(model_cfg, cfg, frames, tmp_path / "codec", fusion="fcooper", device="cpu", progress=False,
                init=tmp_path / "base")
    before, after = base.detector.state_dict(), run.detector.state_dict()
    for key in before:
        if key.startswith(("encoder.", "backbone.")):
            assert torch.equal(before[key], after[key]), key  # weights and BatchNorm statistics alike
    start = CooperativeDetector(model_cfg)
    start.load_state_dict(before, strict=False)  # the base weights, the codec still random
    fit_codec(start, frames, 2)  # the PCA start the run began from
    assert not torch.allclose(after["codec.encoder.weight"], start.codec.encoder.weight)  # and learned from it
    assert any(not torch.equal(before[k], after[k]) for k in before if k.startswith("anchor_head."))


def test_freeze_names_a_missing_module(tmp_path):
    frames = synthetic_frames(2, seed=5, points_per_box=150, ground_points=1500)
    with pytest.raises(ValueError, match="train.freeze"):
        train(tiny_model_config(), TrainConfig(batch_size=2, steps=1, val_every=0, freeze=("extractr",)),
              frames, tmp_path / "x", fusion="fcooper", device="cpu", progress=False)
