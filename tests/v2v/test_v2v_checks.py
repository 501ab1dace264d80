"""Receiver checks: each kind of bad message is refused with its own reason, and counted."""
import numpy as np
import pytest

from coff.geometry.grid import BEVGrid
from coff.geometry.transforms import pose_to_matrix
from coff.v2v.checks import CheckConfig, MessageChecker, ReceiverSpec, feature_bound
from coff.v2v.keys import TrustStore, generate_keys, generate_private_key, load_private_key
from coff.v2v.message import Rejected, RejectReason, encode_message

SHAPE = (128, 100, 88)
NOW = 1_700_000_000_000_000_000
MS = 1_000_000
RECEIVER_POSE = pose_to_matrix([0.0, 0.0, 1.9, 0, 0, 0])


def sparse_map(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    occupied = rng.random(SHAPE[1:]) < 0.15
    return (np.maximum(rng.normal(0.3, 1.0, SHAPE), 0) * occupied).astype(np.float32)


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    out = tmp_path_factory.mktemp("keys")
    paths = generate_keys([1, 2], out)
    return {i: load_private_key(p) for i, p in paths.items()}, TrustStore.from_dir(out / "trust")


_SEQ = iter(range(1000, 10**6))


def make(keys, sender=2, seq=None, age_ms=10.0, fmap=None, pose=(20.0, 5.0, 1.9, 0, 90, 0), grid=BEVGrid(),
         model="pillars-x", key=None, encoding="sparse16") -> bytes:
    private = key if key is not None else keys[0][sender]
    seq = next(_SEQ) if seq is None else seq  # unique, so no case is mistaken for a replay
    return encode_message(sparse_map() if fmap is None else fmap, sender=sender, seq=seq,
                          gen_ns=NOW - int(age_ms * MS), scenario="s", frame="000068", pose=pose, grid=grid,
                          model=model, encoding=encoding, compression="zstd", private_key=private)


def checker(keys, **cfg) -> MessageChecker:
    spec = ReceiverSpec(grid=BEVGrid(), model_id="pillars-x", shape=SHAPE)
    return MessageChecker(keys[1], spec, CheckConfig(value_bound=50.0, **cfg))


def test_valid_message_is_accepted(keys):
    accepted = checker(keys).check(make(keys), NOW, RECEIVER_POSE)
    assert accepted.header.sender == 2
    np.testing.assert_allclose(accepted.features, sparse_map(), rtol=2**-10, atol=1e-7)


def bad_messages(keys):
    nan_map = sparse_map()
    nan_map[3, 10, 10] = np.nan
    huge_map = sparse_map()
    huge_map[5, 20, 20] = 1e4
    negative = sparse_map()
    negative[0, 0, 0] = -1.0
    tampered = bytearray(make(keys))
    tampered[-80] ^= 0x01  # last payload bytes, before the signature
    return {
        "tampered": (bytes(tampered), RejectReason.BAD_SIGNATURE),
        "forged": (make(keys, key=generate_private_key()), RejectReason.BAD_SIGNATURE),
        "unknown_sender": (make(keys, sender=9, key=generate_private_key()), RejectReason.UNKNOWN_SENDER),
        "stale": (make(keys, age_ms=250), RejectReason.STALE),
        "future": (make(keys, age_ms=-60), RejectReason.FUTURE),
        "far": (make(keys, pose=(90.0, 0, 1.9, 0, 0, 0)), RejectReason.IMPLAUSIBLE_POSE),
        "tilted": (make(keys, pose=(5.0, 0, 1.9, 80, 0, 0)), RejectReason.IMPLAUSIBLE_POSE),
        "grid": (make(keys, fmap=sparse_map()[:, :50], grid=BEVGrid(y_range=(-20.0, 20.0))), RejectReason.GRID_MISMATCH),
        "shape": (make(keys, fmap=sparse_map()[:64]), RejectReason.SHAPE_MISMATCH),
        "model": (make(keys, model="other-model"), RejectReason.MODEL_MISMATCH),
        "non_finite": (make(keys, fmap=nan_map, encoding="dense32"), RejectReason.NON_FINITE),
        "out_of_bounds": (make(keys, fmap=huge_map, encoding="dense32"), RejectReason.OUT_OF_BOUNDS),
        "negative": (make(keys, fmap=negative, encoding="dense32"), RejectReason.OUT_OF_BOUNDS),
        "malformed": (b"COFF\x00\x01garbage", RejectReason.MALFORMED),
    }


def test_each_bad_message_rejected_with_its_reason_counted(keys, caplog):
    check = checker(keys)
    cases = bad_messages(keys)
    for name, (data, reason) in cases.items():
        with pytest.raises(Rejected) as err:
            check.check(data, NOW, RECEIVER_POSE)
        assert err.value.reason is reason, name
    expected = {}
    for _, reason in cases.values():
        expected[reason.value] = expected.get(reason.value, 0) + 1
    assert dict(check.rejections) == expected
    assert sum(1 for r in caplog.records if r.name == "coff.v2v.checks" and "rejected" in r.message) == len(cases)


@pytest.mark.parametrize("value, reason", [(np.nan, RejectReason.NON_FINITE), (np.inf, RejectReason.NON_FINITE),
                                           (-np.inf, RejectReason.NON_FINITE), (-60.0, RejectReason.OUT_OF_BOUNDS)])
def test_restored_map_checked_after_the_codec(keys, value, reason):
    """A finite code whose restored map is bad (a codec's overflow): refused on the map that would be fused;
    the one bad cell is among zeros, and -60 is past the bound only in magnitude."""
    def restore(header, payload):
        fmap = np.zeros(SHAPE, np.float32)
        fmap[7, 40, 30] = value
        return fmap

    spec = ReceiverSpec(grid=BEVGrid(), model_id="pillars-x", shape=SHAPE, restore=restore)
    check = MessageChecker(keys[1], spec, CheckConfig(value_bound=50.0, nonnegative=False))
    with pytest.raises(Rejected) as err:
        check.check(make(keys), NOW, RECEIVER_POSE)
    assert err.value.reason is reason


def test_oversize_counted(keys):
    check = checker(keys, max_message_bytes=10_000)
    assert check.accept(make(keys), NOW, RECEIVER_POSE) is None
    assert check.rejections == {"oversize": 1}


def test_replay_inside_window_rejected_new_seq_accepted(keys):
    check = checker(keys)
    first = make(keys, seq=5)
    check.check(first, NOW, RECEIVER_POSE)
    with pytest.raises(Rejected) as err:
        check.check(first, NOW + 20 * MS, RECEIVER_POSE)  # same bytes 20 ms later
    assert err.value.reason is RejectReason.REPLAY
    check.check(make(keys, seq=6), NOW, RECEIVER_POSE)
    check.check(make(keys, sender=1, seq=5), NOW, RECEIVER_POSE)  # same seq, other sender: fine
    with pytest.raises(Rejected) as err:
        check.check(first, NOW + 300 * MS, RECEIVER_POSE)  # past the window it is merely stale
    assert err.value.reason is RejectReason.STALE
    assert check.rejections == {"replay": 1, "stale": 1}


def test_window_edges(keys):
    check = checker(keys)
    check.check(make(keys, seq=1, age_ms=199), NOW, RECEIVER_POSE)
    check.check(make(keys, seq=2, age_ms=-39), NOW, RECEIVER_POSE)
    assert not check.rejections


def test_feature_bound_uses_nonzero_values():
    maps = [sparse_map(0), sparse_map(1)]
    nonzero = np.concatenate([m[m != 0] for m in maps])
    assert feature_bound(maps, k=3.0, quantile=99.0) == pytest.approx(3.0 * np.percentile(nonzero, 99.0), rel=1e-6)
    with pytest.raises(ValueError):
        feature_bound([np.zeros(SHAPE, np.float32)])
