"""What a sender shares (coff.v2v.share): spec strings, spatial selection, the codec on the wire and at
the receiver's checks, and version-1 messages still read."""
import json
import struct

import numpy as np
import pytest
import torch

from coff.geometry.transforms import pose_to_matrix, sender_to_receiver
from coff.model.detector import CooperativeDetector
from coff.train.synthetic import tiny_model_config
from coff.v2v.checks import CheckConfig, MessageChecker, ReceiverSpec
from coff.v2v.keys import TrustStore, generate_keys, load_private_key
from coff.v2v.message import (MAGIC, Rejected, RejectReason, decode_message, encode_message, parse_envelope)
from coff.v2v.share import (MessageConfig, compose, confident_cells, requested_cells, round_trip, wire_shape)
from wire_versions import as_version

NOW = 1_700_000_000_000_000_000


def _detector(wire_channels=None, seed=0) -> CooperativeDetector:
    torch.manual_seed(seed)
    return CooperativeDetector(tiny_model_config(wire_channels=wire_channels)).eval()


def _map(detector, seed=1, share=0.3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    C, (H, W) = detector.cfg.channels, detector.cfg.grid.map_shape
    occupied = torch.rand(H, W, generator=g) < share
    return torch.rand(C, H, W, generator=g) * occupied


@pytest.mark.parametrize("spec", ["sparse16,zstd", "sparse8,lz4,select=0.3:2", "dense16,none,select=0.05:0,request=0.01"])
def test_spec_strings_round_trip(spec):
    cfg = MessageConfig.parse(spec)
    assert MessageConfig.parse(cfg.name) == cfg
    assert cfg.name == spec


def test_spec_defaults_and_errors():
    assert MessageConfig.parse("full") == MessageConfig()
    assert MessageConfig.parse("select=0.2").select_margin == 2
    for bad, words in (("sparse9", "unknown part"), ("select=high", "select=SCORE"), ("select=1.5", "[0, 1]"),
                       ("request=0.1", "select=SCORE too"), ("select=0.2,request=0.5", "select=SCORE too")):
        with pytest.raises(ValueError, match=words.replace("[", r"\[").replace("]", r"\]")):
            MessageConfig.parse(bad)


def test_confident_cells_are_the_scored_cells_dilated_by_the_margin():
    detector = _detector()
    fmap = _map(detector)
    with torch.no_grad():
        scores = torch.sigmoid(detector.head(fmap[None]).cls[0]).amax(dim=0)
    threshold = float(scores.flatten().sort().values[-3])  # exactly the three best cells
    core = confident_cells(detector, fmap, threshold, 0)
    assert int(core.sum()) == 3
    dilated = confident_cells(detector, fmap, threshold, 1).numpy()
    rows, cols = np.nonzero(core.numpy())
    expect = np.zeros_like(dilated)
    for r, c in zip(rows, cols):
        expect[max(r - 1, 0):r + 2, max(c - 1, 0):c + 2] = True
    np.testing.assert_array_equal(dilated, expect)


def test_selection_keeps_only_selected_occupied_cells():
    detector = _detector()
    fmap = _map(detector)
    cfg = MessageConfig(select_score=0.5, select_margin=1)
    keep = confident_cells(detector, fmap, 0.5, 1)
    payload = compose(detector, fmap, cfg)
    sent = np.any(payload != 0, axis=0)
    np.testing.assert_array_equal(sent, keep.numpy() & (fmap != 0).any(0).numpy())
    np.testing.assert_array_equal(payload[:, sent], fmap.numpy()[:, sent])  # kept cells unchanged


def test_requested_cells_are_those_the_receiver_does_not_see():
    detector = _detector()
    H, W = detector.cfg.grid.map_shape
    receiver_map = torch.zeros(detector.cfg.channels, H, W)
    receiver_map[:, : H // 2] = 1.0  # the receiver sees the lower half of its grid (y < 0) only
    same_place = requested_cells(receiver_map, np.eye(4), detector.cfg.grid)
    assert not same_place[: H // 2].any() and same_place[H // 2:].all()
    # a sender 100 m ahead: nothing of its grid lies in the receiver's, so it may send everything
    T_r2s = sender_to_receiver(pose_to_matrix([0, 0, 0, 0, 0, 0]), pose_to_matrix([100.0, 0, 0, 0, 0, 0]))
    assert requested_cells(receiver_map, T_r2s, detector.cfg.grid).all()


def test_codec_message_carries_the_code_and_the_checker_restores_the_map(tmp_path):
    detector = _detector(wire_channels=8)
    fmap = _map(detector)
    paths = generate_keys([1, 2], tmp_path)
    data = encode_message(compose(detector, fmap, MessageConfig()), sender=2, seq=1, gen_ns=NOW, scenario="s",
                          frame="000001", pose=(5.0, 0, 1.9, 0, 0, 0), grid=detector.cfg.grid,
                          model=detector.model_id, codec="c8", private_key=load_private_key(paths[2]))
    header = parse_envelope(data).header
    assert header.codec == "c8" and tuple(header.shape) == wire_shape(detector) == (8, *detector.cfg.grid.map_shape)
    checker = MessageChecker(TrustStore.from_dir(tmp_path / "trust"), ReceiverSpec.of_detector(detector),
                             CheckConfig(value_bound=1e6))
    accepted = checker.check(data, NOW, pose_to_matrix([0, 0, 1.9, 0, 0, 0]))
    with torch.no_grad():
        expect = detector.codec(fmap[None])[0].numpy()
    np.testing.assert_allclose(accepted.features, expect, rtol=2e-3, atol=2e-3)  # fp16 code on the wire
    assert accepted.features.shape == tuple(fmap.shape)

    plain = ReceiverSpec.of_detector(_detector())  # a receiver without the codec refuses the message
    other = MessageChecker(TrustStore.from_dir(tmp_path / "trust"), plain, CheckConfig())
    with pytest.raises(Rejected) as err:
        other.check(data, NOW, pose_to_matrix([0, 0, 1.9, 0, 0, 0]))
    assert err.value.reason in (RejectReason.SHAPE_MISMATCH, RejectReason.MODEL_MISMATCH, RejectReason.CODEC_MISMATCH)


def test_round_trip_sizes_and_maps():
    detector = _detector(wire_channels=8)
    fmap = _map(detector)
    full, full_bytes = round_trip(detector, fmap, MessageConfig(encoding="sparse32", compression="none"))
    with torch.no_grad():
        np.testing.assert_allclose(full.numpy(), detector.codec(fmap[None])[0].numpy(), rtol=1e-5, atol=1e-5)
    cells = int((fmap != 0).any(0).sum())
    assert full_bytes > cells * (2 + 8 * 4)  # index + 8 float32 values per occupied cell, plus header
    assert full_bytes < cells * (2 + 8 * 4) + 2000
    few, few_bytes = round_trip(detector, fmap, MessageConfig(encoding="sparse32", compression="none",
                                                              select_score=0.9, select_margin=0))
    assert few_bytes < full_bytes and int((few != 0).any(0).sum()) < cells


def _v1_message(fmap: np.ndarray) -> bytes:
    """A message exactly as a version-1 sender wrote it (no codec, no cells in the header)."""
    return as_version(encode_message(fmap, sender=2, seq=1, gen_ns=NOW, scenario="s", frame="000001",
                                     pose=np.zeros(6), grid=tiny_model_config().grid, model="m",
                                     encoding="sparse16", compression="zstd"), 1)


def test_version_1_messages_are_still_read_as_full_maps():
    fmap = _map(_detector()).numpy()
    header, decoded = decode_message(_v1_message(fmap))
    assert header.version == 1 and header.codec == "" and header.cells == "occupied"
    np.testing.assert_allclose(decoded, fmap, rtol=2**-10, atol=1e-7)


def test_a_version_1_header_with_version_2_fields_is_malformed():
    data = bytearray(_v1_message(_map(_detector()).numpy()))
    data[4:6] = struct.pack(">H", 2)  # claims version 2 but lacks codec / cells
    with pytest.raises(Rejected) as err:
        decode_message(bytes(data))
    assert err.value.reason is RejectReason.MALFORMED


def test_a_request_lowers_the_score_only_where_the_receiver_asked():
    detector = _detector()
    fmap = _map(detector, share=0.6)
    H, W = detector.cfg.grid.map_shape
    asked = torch.zeros(H, W, dtype=torch.bool)
    asked[:, : W // 2] = True
    with torch.no_grad():
        scores = torch.sigmoid(detector.head(fmap[None]).cls[0]).amax(dim=0).flatten()
    hi, lo = (float(torch.quantile(scores, q)) for q in (0.95, 0.6))  # an untrained head scores about 0.01
    cfg = MessageConfig(select_score=hi, select_margin=0, request=lo)
    sent = np.any(compose(detector, fmap, cfg, asked) != 0, axis=0)
    occupied = (fmap != 0).any(0).numpy()
    high = confident_cells(detector, fmap, hi, 0).numpy()
    low = confident_cells(detector, fmap, lo, 0).numpy()
    assert (low & ~high & occupied).any()  # the case is not empty: some cells pass only the lower score
    np.testing.assert_array_equal(sent, occupied & (high | (low & asked.numpy())))
