"""Which split a command reads when none is given: KITTI's from its layout, else ``test``."""
from __future__ import annotations

from pathlib import Path

import pytest

from coff.data.datasets import resolve_split
from coff.data.errors import DataError


def _kitti_split(root: Path, name: str) -> Path:
    folder = root / name / "velodyne"
    folder.mkdir(parents=True)
    (folder / "000000.bin").write_bytes(b"\0" * 16)
    return root / name


def test_kitti_root_reads_training_when_present(tmp_path):
    _kitti_split(tmp_path, "testing")
    assert resolve_split(tmp_path, None, "kitti") == (tmp_path, "testing")
    _kitti_split(tmp_path, "training")
    assert resolve_split(tmp_path, None, "kitti") == (tmp_path, "training")
    assert resolve_split(tmp_path, None, "auto") == (tmp_path, "training")  # the layout tells KITTI too


def test_a_split_folder_given_as_root_becomes_root_and_split(tmp_path):
    split = _kitti_split(tmp_path, "training")
    assert resolve_split(split, None, "kitti") == (tmp_path, "training")


def test_a_given_split_and_other_formats(tmp_path):
    _kitti_split(tmp_path, "training")
    assert resolve_split(tmp_path, "testing", "kitti") == (tmp_path, "testing")  # given: as it is
    (tmp_path / "opv2v" / "test").mkdir(parents=True)
    assert resolve_split(tmp_path / "opv2v", None, "auto") == (tmp_path / "opv2v", "test")
    assert resolve_split(tmp_path / "missing", None, "kitti") == (tmp_path / "missing", "test")  # open_dataset says


def test_another_split_name_is_taken_when_it_is_the_only_one(tmp_path):
    _kitti_split(tmp_path, "test")  # coff simulate --format kitti --split test
    assert resolve_split(tmp_path, None, "kitti") == (tmp_path, "test")
    _kitti_split(tmp_path, "val")
    with pytest.raises(DataError, match="several KITTI split folders"):
        resolve_split(tmp_path, None, "kitti")
    _kitti_split(tmp_path, "testing")
    assert resolve_split(tmp_path, None, "kitti") == (tmp_path, "testing")


def test_no_kitti_layout_is_one_clear_error(tmp_path):
    (tmp_path / "training" / "label_2").mkdir(parents=True)
    with pytest.raises(DataError, match="not a KITTI root"):
        resolve_split(tmp_path, None, "kitti")
