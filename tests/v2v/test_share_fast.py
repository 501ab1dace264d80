"""The sender's selection scores from the class convolution alone give the full head's scores and the
same message bytes (issue #27)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from coff.model.detector import CooperativeDetector
from coff.train.synthetic import tiny_model_config
from coff.v2v.message import encode_message, parse_envelope
from coff.v2v.share import MessageConfig, cell_scores, codec_name, compose


def _reference_cell_scores(detector, fmap):
    return torch.sigmoid(detector.head(fmap[None]).cls[0]).amax(dim=0)


def _detector(split: str, wire_channels=None, seed=0) -> CooperativeDetector:
    torch.manual_seed(seed)
    cfg = dataclasses.replace(tiny_model_config(wire_channels=wire_channels), split=split)
    return CooperativeDetector(cfg).eval()


def _map(detector, seed=1, share=0.3) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    C, (H, W) = detector.cfg.channels, detector.cfg.grid.map_shape
    return torch.rand(C, H, W, generator=g) * (torch.rand(H, W, generator=g) < share)


@pytest.mark.parametrize("split", ["backbone", "extractor"])
@pytest.mark.parametrize("wire_channels", [None, 4])
def test_cls_only_scores_and_message_bytes_unchanged(split, wire_channels):
    detector = _detector(split, wire_channels)
    for seed in range(3):
        fmap = _map(detector, seed)
        with torch.inference_mode():
            fast, slow = cell_scores(detector, fmap), _reference_cell_scores(detector, fmap)
        assert torch.equal(fast.view(torch.int32), slow.view(torch.int32))
        cfg = MessageConfig.parse("sparse8,select=0.5:1")
        payload = compose(detector, fmap, cfg)
        keep = np.asarray(torch.nn.functional.max_pool2d((slow >= 0.5).float()[None, None], 3, 1, 1)[0, 0] > 0)
        code = fmap if detector.codec is None else detector.codec.compress(fmap[None])[0]
        expected = (code * torch.from_numpy(keep).to(code.dtype)).detach().numpy()
        assert np.array_equal(payload, expected)
        kw = dict(sender=1, seq=0, gen_ns=0, scenario="s", frame="000000", pose=np.zeros(6),
                  grid=detector.cfg.grid, model=detector.model_id, encoding="sparse8", codec=codec_name(detector),
                  cells=cfg.cells)
        a, b = parse_envelope(encode_message(payload, **kw)), parse_envelope(encode_message(expected, **kw))
        assert bytes(a.payload) == bytes(b.payload)
        # the same header but for the timing fields it records (encode_us, sent_ns)
        untimed = lambda h: dataclasses.replace(h, encode_us=0, sent_ns=0)
        assert untimed(a.header) == untimed(b.header)


def test_a_patched_head_is_used_whole():
    detector = _detector("extractor")
    fmap = _map(detector)
    calls = []
    original = detector.head

    def head(x):
        calls.append(x.shape)
        return original(x)

    object.__setattr__(detector, "head", head)  # what an installed inference runtime does
    scores = cell_scores(detector, fmap)
    assert calls and torch.equal(scores, _reference_cell_scores(detector, fmap))
