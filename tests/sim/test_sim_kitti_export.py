"""`coff simulate --format kitti`: the receiver's frames as KITTI samples that coff's KITTI reader reads back."""
import numpy as np
import pytest

from coff.data.kitti import DEFAULT_IMAGE_SIZE, KittiDataset, write_kitti_sample
from coff.geometry.boxes import box_corners
from coff.geometry.camera import points_in_fov
from coff.sim.simulate import SimConfig, simulate_scenario


@pytest.fixture(scope="module")
def frame():
    return next(simulate_scenario(SimConfig(scenario="multilane", lidar="hdl64", n_senders=0, n_frames=1, seed=2,
                                            split="test")))


def test_labels_read_back_as_the_seen_vehicles_in_the_image(tmp_path, frame):
    write_kitti_sample(tmp_path, frame, "000007")
    (back,) = list(KittiDataset(tmp_path))
    assert back.timestamp == "000007" and back.camera is not None
    np.testing.assert_array_equal(back.receiver.points, frame.receiver.points)
    boxes = frame.gt_in_receiver_frame()
    seen = frame.gt.visibility[frame.receiver.cav_id] >= 1
    # Oracle: a box is in the image when all its corners are in front of the camera and some corner
    # projects inside the image (the camera model of coff.geometry.camera).
    corners = box_corners(boxes)
    in_image = np.array([points_in_fov(np.column_stack([c, np.zeros(8)]).astype(np.float32), back.camera).any()
                         and np.all(c[:, 0] > 0.8) for c in corners])
    want = boxes[seen & in_image]
    got = back.gt.boxes
    assert len(got) == len(want) > 5
    order = lambda b: np.lexsort((b[:, 1], b[:, 0]))  # noqa: E731
    np.testing.assert_allclose(got[order(got)][:, :6], want[order(want)][:, :6], atol=1e-5)
    # Vehicles in the image with no point are DontCare rects, not labels.
    assert len(back.camera.dontcare) == int((~seen & in_image).sum())
    assert back.camera.image_size == DEFAULT_IMAGE_SIZE
    assert set(back.gt.kinds) <= {"car", "van", "truck"}


def test_cli_kitti_format_writes_receiver_samples_and_refuses_to_overwrite(tmp_path):
    from coff.cli import main
    args = ["simulate", "--format", "kitti", "--scenario", "intersection", "--lidar", "vlp16", "--senders", "1",
            "--scenarios", "1", "--frames", "2", "--split", "test", "--seed", "3", "--out", str(tmp_path)]
    assert main(args) == 0
    ids = sorted(p.stem for p in (tmp_path / "test" / "velodyne").glob("*.bin"))
    assert ids == ["intersection_3_000_000068", "intersection_3_000_000070"]
    before = (tmp_path / "test" / "velodyne" / f"{ids[0]}.bin").read_bytes()
    assert main(args) == 2  # exists: refused, one line, nothing written
    assert (tmp_path / "test" / "velodyne" / f"{ids[0]}.bin").read_bytes() == before
    assert len(KittiDataset(tmp_path, "test")) == 2
