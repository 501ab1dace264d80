"""The frame cache: a frame read once comes back equal, from memory or from the disk tier."""
from __future__ import annotations

import os

import numpy as np

from coff.data.cache import CachedFrames, cached, frame_key
from coff.data.opv2v import OPV2VDataset


def _same(a, b) -> bool:
    return (a.scenario, a.timestamp) == (b.scenario, b.timestamp) and all(
        np.array_equal(x.points, y.points) and np.array_equal(x.pose, y.pose) for x, y in zip(a.agents, b.agents)) \
        and np.array_equal(a.gt.boxes, b.gt.boxes)


def test_disk_tier_round_trip_shared_by_two_caches(format_roots, tmp_path, monkeypatch):
    data = OPV2VDataset(format_roots["opv2v"], "test")
    first = CachedFrames(data, disk=tmp_path / "cache")
    frames = [first[i] for i in range(len(data))]
    assert len(list((tmp_path / "cache").glob("*.pkl"))) == len(data)
    second = CachedFrames(data, disk=tmp_path / "cache")  # another run: must not read the dataset
    monkeypatch.setattr(OPV2VDataset, "__getitem__", lambda self, i: (_ for _ in ()).throw(AssertionError("read")))
    for i, frame in enumerate(frames):
        assert _same(second[i], frame)


def test_a_scenario_written_again_gets_a_new_key_and_a_torn_file_is_read_again(format_roots, tmp_path):
    data = OPV2VDataset(format_roots["opv2v"], "test")
    key = frame_key(data, 0)
    scenario_dir = data.split_dir / data._frames[0][0]
    stat = scenario_dir.stat()
    os.utime(scenario_dir, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    try:
        assert frame_key(data, 0) != key
    finally:
        os.utime(scenario_dir, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    (tmp_path / f"{key}.pkl").write_bytes(b"\x80\x05torn")
    assert _same(CachedFrames(data, disk=tmp_path)[0], data[0])
    assert frame_key([data[0]], 0) is None  # a plain list has no stable key: served, never stored
    assert cached(data) is data
