"""BEV rendering and the ``coff show`` command on a synthetic frame."""
from __future__ import annotations

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from coff.cli import main
from coff.data.commands import resolve_timestamp
from coff.data.opv2v import write_frame
from coff.data.render import draw_boxes, points_on_objects, render_frame
from coff.data.types import AgentObservation, CoopFrame, GroundTruth
from coff.geometry.transforms import pose_to_matrix

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _frame(timestamp: str = "000010", with_visibility: bool = True) -> CoopFrame:
    rng = np.random.default_rng(0)
    boxes = np.array([[8.0, 2.0, 0.0, 4.0, 2.0, 1.5, 0.3], [25.0, -6.0, 0.0, 4.5, 2.0, 1.6, -1.2],
                      [-12.0, 10.0, 0.0, 4.0, 1.8, 1.5, 2.0]])
    agents = []
    for cav_id, pose in ((1, [0, 0, 1.8, 0, 0, 0]), (2, [30, 5, 1.8, 0, 170, 0])):
        T = pose_to_matrix(pose)
        points = np.column_stack([rng.uniform(-40, 40, (2000, 2)), rng.uniform(-2, 0, 2000),
                                  rng.uniform(0, 1, 2000)]).astype(np.float32)
        agents.append(AgentObservation(cav_id=cav_id, pose=T, points=points))
    visibility = {1: np.array([30, 0, 4]), 2: np.array([10, 50, 0])} if with_visibility else {}
    return CoopFrame("town", timestamp, agents, GroundTruth(boxes=boxes, ids=np.array([7, 8, 9]),
                                                            visibility=visibility))


def test_render_frame_writes_a_real_png(tmp_path):
    out = render_frame(_frame(), tmp_path / "sub" / "f.png")
    data = out.read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 20_000
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert width > 500 and height > 500


def test_points_on_objects_uses_visibility_or_counts_points():
    assert points_on_objects(_frame()).tolist() == [40, 50, 4]
    frame = _frame(with_visibility=False)
    frame.agents[0].points = np.array([[8.0, 2.0, -1.8, 0.5], [8.5, 2.2, -1.8, 0.5], [0, 0, 0, 0]], np.float32)
    frame.agents[1].points = np.zeros((0, 4), np.float32)
    assert points_on_objects(frame).tolist() == [2, 0, 0]


def test_draw_boxes_shades_by_value():
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    mappable = draw_boxes(ax, _frame().gt.boxes, values=np.array([0.0, 5.0, 10.0]))
    faces = ax.collections[0].get_facecolor()  # one polygon per box, shaded by its value
    assert len(ax.collections[0].get_paths()) == 3 and len(faces) == 3 and tuple(faces[0]) != tuple(faces[2])
    np.testing.assert_allclose(faces[2], mappable.to_rgba(10.0, alpha=0.6))
    assert mappable.norm.vmax == 10.0
    assert draw_boxes(ax, np.zeros((0, 7))) is None


def test_resolve_timestamp():
    stamps = ["000010", "000012", "000014"]
    assert resolve_timestamp(stamps, "000012") == "000012"
    assert resolve_timestamp(stamps, "2") == "000014" and resolve_timestamp(stamps, "-1") == "000014"
    with pytest.raises(ValueError, match="out of range"):
        resolve_timestamp(stamps, "3")
    with pytest.raises(ValueError, match="neither"):
        resolve_timestamp(stamps, "abc")


def test_coff_show_cli(tmp_path, capsys):
    for t in ("000010", "000012"):
        write_frame(tmp_path / "data", "test", _frame(t))
    out = tmp_path / "frame.png"
    assert main(["show", str(tmp_path / "data"), "--scenario", "town", "--frame", "1", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC and "000012" in capsys.readouterr().out
    assert main(["show", str(tmp_path / "data"), "--scenario", "nope", "--out", str(out)]) == 2
    assert "unknown scenario" in capsys.readouterr().err
