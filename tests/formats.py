"""Small datasets in every on-disk format coff reads, built from one simulated scene.

* OPV2V: coff's own writer.
* V2XSet: the same, with the sender as a roadside unit (cav id -1).
* V2V4Real: each vehicle's ``vehicles`` in its own LiDAR frame, per-vehicle object ids, ``ass_id``
  for the cars both vehicles labelled, ``obj_type``, a pedestrian, and every number a numpy object
  written with plain ``yaml.dump`` — the way V2V4Real's tooling wrote the real files.
* KITTI: the receiver's cloud as ``velodyne/*.bin``, a calib with the usual axis swap, labels in the
  rectified camera frame and a DontCare row.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml

from coff.data.pcd import write_pcd
from coff.data.types import CoopFrame, GroundTruth
from coff.geometry.boxes import world_box_to_opv2v, world_to_sensor_boxes
from coff.geometry.conventions import wrap_angle

SCENARIO = "intersection_5_000"
# LiDAR -> camera: cam x = -velo y, cam y = -velo z, cam z = velo x (KITTI's axes), 0.27 m apart.
VELO_TO_CAM = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27]])
P2 = np.array([[700.0, 0.0, 621.0, 0.0], [0.0, 700.0, 187.5, 0.0], [0.0, 0.0, 1.0, 0.0]])


def simulated_frames(n_frames: int = 2, seed: int = 5) -> list[CoopFrame]:
    from coff.sim.simulate import SimConfig, simulate_scenario

    cfg = SimConfig(scenario="intersection", lidar="vlp16", n_senders=1, n_frames=n_frames, seed=seed, index=0,
                    split="test")
    return list(simulate_scenario(cfg))


def as_roadside_unit(frame: CoopFrame) -> CoopFrame:
    """The frame with its sender renamed -1 (V2XSet's roadside unit) and its own box out of the GT."""
    sender = frame.agents[1]
    keep = frame.gt.ids != sender.cav_id
    visibility = {(-1 if c == sender.cav_id else c): v[keep] for c, v in frame.gt.visibility.items()}
    kinds = None if frame.gt.kinds is None else [k for k, m in zip(frame.gt.kinds, keep) if m]
    gt = GroundTruth(frame.gt.boxes[keep], frame.gt.ids[keep], visibility, kinds)
    rsu = type(sender)(cav_id=-1, pose=sender.pose, points=sender.points, speed=0.0)
    return CoopFrame(frame.scenario, frame.timestamp, [frame.agents[0], rsu], gt)


def _numpy_list(values) -> list:
    return [np.float64(v) for v in np.ravel(values)]


def v2v4real_params(frame: CoopFrame, k: int, associated: set[int]) -> dict:
    """Agent k's yaml as V2V4Real has it: boxes in its LiDAR frame, ids 0.. of its own, numpy numbers."""
    agent = frame.agents[k]
    seen = frame.gt.visibility[agent.cav_id]
    local = world_to_sensor_boxes(frame.gt.boxes, agent.pose)
    vehicles, local_id = {}, 0
    for oid, box, n in zip(frame.gt.ids, local, seen):
        if n == 0 or oid == agent.cav_id:
            continue
        entry = {key: _numpy_list(v) for key, v in world_box_to_opv2v(box).items()}
        vehicles[local_id] = {"angle": entry["angle"], "ass_id": int(oid) if oid in associated else -1,
                              "center": entry["center"], "extent": entry["extent"], "location": entry["location"],
                              "obj_type": "Car"}
        local_id += 1
    vehicles[local_id] = {"angle": _numpy_list([0, 0, 0]), "ass_id": -1, "center": _numpy_list([0, 0, 0.9]),
                          "extent": _numpy_list([0.3, 0.3, 0.9]), "location": _numpy_list([5.0, 3.0, -1.7]),
                          "obj_type": "Pedestrian"}
    return {"lidar_pose": [_numpy_list(row) for row in agent.pose], "true_ego_pos": np.array(agent.pose),
            "ego_speed": np.float64(agent.speed), "vehicles": vehicles}


def write_v2v4real(root: Path, split: str, frame: CoopFrame, names=("0", "1")) -> set[int]:
    """Write ``frame`` as V2V4Real's two vehicles ``0`` and ``1``; returns the associated object ids."""
    seen = np.stack([frame.gt.visibility[a.cav_id] > 0 for a in frame.agents])
    associated = {int(o) for o, both in zip(frame.gt.ids, seen.all(axis=0)) if both}
    for k, name in enumerate(names):
        folder = Path(root) / split / frame.scenario / name
        folder.mkdir(parents=True, exist_ok=True)
        write_pcd(folder / f"{frame.timestamp}.pcd", frame.agents[k].points)
        (folder / f"{frame.timestamp}.yaml").write_text(yaml.dump(v2v4real_params(frame, k, associated)))
    return associated


def kitti_label_line(box: np.ndarray, kind: str = "Car") -> str:
    """A LiDAR-frame box -> a KITTI label row (rectified camera = camera here, R0 = identity)."""
    x, y, z, l, w, h, yaw = box
    cam = VELO_TO_CAM[:, :3] @ [x, y, z] + VELO_TO_CAM[:, 3]
    bottom = cam + [0.0, h / 2, 0.0]
    ry = float(wrap_angle(-yaw - math.pi / 2))
    return f"{kind} 0.00 0 0.00 0 0 100 100 {h:.6f} {w:.6f} {l:.6f} {bottom[0]:.6f} {bottom[1]:.6f} {bottom[2]:.6f} {ry:.6f}"


def write_kitti(root: Path, frame: CoopFrame, frame_id: str) -> None:
    """The receiver of ``frame`` as one KITTI sample under ``root/training``."""
    base = Path(root) / "training"
    for sub in ("velodyne", "calib", "label_2"):
        (base / sub).mkdir(parents=True, exist_ok=True)
    frame.receiver.points.astype(np.float32).tofile(base / "velodyne" / f"{frame_id}.bin")
    r0 = " ".join(["1", "0", "0", "0", "1", "0", "0", "0", "1"])
    p2 = " ".join(f"{v:.6e}" for v in P2.ravel())
    tr = " ".join(f"{v:.6e}" for v in VELO_TO_CAM.ravel())
    (base / "calib" / f"{frame_id}.txt").write_text(f"P0: {p2}\nP1: {p2}\nP2: {p2}\nP3: {p2}\nR0_rect: {r0}\n"
                                                    f"Tr_velo_to_cam: {tr}\nTr_imu_to_velo: {tr}\n")
    boxes = frame.gt_in_receiver_frame()[frame.gt.visibility[frame.receiver.cav_id] > 0]
    lines = [kitti_label_line(b) for b in boxes if b[0] > 1.0]  # KITTI labels only what is ahead
    lines.append("DontCare -1 -1 -10 1000 150 1100 250 -1 -1 -1 -1000 -1000 -1000 -10")
    (base / "label_2" / f"{frame_id}.txt").write_text("\n".join(lines) + "\n")
