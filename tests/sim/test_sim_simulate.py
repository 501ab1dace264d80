"""Simulated cooperative frames: determinism, labels in boxes, agents, motion, layouts, CLI."""
import dataclasses

import numpy as np
import pytest
import yaml

from coff.data.errors import DataError
from coff.geometry.boxes import points_in_boxes
from coff.geometry.iou import bev_intersection_area
from coff.geometry.transforms import transform_points
from coff.sim.actors import VEHICLE_SIZES
from coff.sim.materials import material_code
from coff.sim.mesh import GROUND, PERSON
from coff.sim.scenes import SCENARIOS
from coff.sim.simulate import SimConfig, build_scenario, prepare, render_frame, scenario_configs, simulate_scenario
from coff.sim.world import ground_z

SIMS = {}


@pytest.fixture(scope="module")
def rendered():
    """One 2-sender vlp16 frame per scenario kind, with the labelled scans."""
    out = {}
    for kind in SCENARIOS:
        cfg = SimConfig(scenario=kind, n_senders=2, seed=11)
        sim = prepare(cfg)
        SIMS[kind] = sim
        out[kind] = (cfg, sim.scene, *render_frame(sim, 0))
    return out


def world_boxes(kind: str, t: float) -> dict:
    sim = SIMS[kind]
    vehicles = sim.scene.vehicles
    return {v.vid: v.world_box(t, z) for v, z in zip(vehicles, ground_z(sim.terrain, vehicles, t))}


def frame_bytes(cfg):
    return [(a.cav_id, a.points.tobytes(), a.pose.tobytes()) for f in simulate_scenario(cfg) for a in f.agents]


def test_same_seed_same_bytes_different_seed_or_split_differs():
    cfg = SimConfig(scenario="intersection", n_frames=2, seed=3)
    assert frame_bytes(cfg) == frame_bytes(SimConfig(scenario="intersection", n_frames=2, seed=3))
    assert frame_bytes(cfg) != frame_bytes(SimConfig(scenario="intersection", n_frames=2, seed=4))
    assert frame_bytes(cfg) != frame_bytes(SimConfig(scenario="intersection", n_frames=2, seed=3, split="test"))


@pytest.mark.parametrize("kind", SCENARIOS)
def test_points_on_each_vehicle_lie_in_its_world_box(rendered, kind):
    cfg, scene, frame, scans = rendered[kind]
    boxes = world_boxes(kind, 0.0)
    speed = {v.vid: v.state(0.0)[3] for v in scene.vehicles}
    checked = 0
    for agent, scan in zip(frame.agents, scans):
        world = transform_points(scan.points, agent.pose)
        for vid in np.unique(scan.owner[scan.owner >= 0]):
            mine = world[scan.owner == vid]
            if len(mine) < 30:
                continue
            # Mirrors stick out of the box; a moving car is seen where it is when each column fires
            # (up to half a sweep, 0.05 s, from the frame time), as on a real spinning LiDAR.
            # The agent moves during its sweep too: an uncorrected scan is skewed by its own motion.
            margin = 0.3 + 0.05 * (speed[vid] + speed[agent.cav_id])
            inside = points_in_boxes(mine, boxes[vid][None], margin=margin)[0]
            assert inside.mean() >= 0.85, (kind, agent.cav_id, vid)  # mixed pixels at edges aside
            checked += 1
    assert checked >= 10


def test_vehicle_seen_by_two_agents_lands_in_the_same_world_box(rendered):
    cfg, scene, frame, scans = rendered["intersection"]
    a, b = frame.agents[:2]
    both = np.intersect1d(scans[0].owner[scans[0].owner >= 0], scans[1].owner[scans[1].owner >= 0])
    shared = [v for v in both if (scans[0].owner == v).sum() >= 10 and (scans[1].owner == v).sum() >= 10]
    assert shared, "no vehicle seen well by two agents"
    gt_index = {int(i): k for k, i in enumerate(frame.gt.ids)}
    speed = {v.vid: v.state(0.0)[3] for v in scene.vehicles}
    for vid in shared:
        box = frame.gt.boxes[gt_index[int(vid)]][None]
        for agent, scan in ((a, scans[0]), (b, scans[1])):
            world = transform_points(scan.points[scan.owner == vid], agent.pose)
            margin = 0.3 + 0.05 * (speed[vid] + speed[agent.cav_id])
            assert points_in_boxes(world, box, margin=margin)[0].mean() >= 0.9


@pytest.mark.parametrize("kind", SCENARIOS)
def test_agents_gt_and_visibility(rendered, kind):
    cfg, scene, frame, scans = rendered[kind]
    ids = [a.cav_id for a in frame.agents]
    assert len(ids) == 3 and ids[0] == min(ids) and all(isinstance(i, int) for i in ids)
    receiver = frame.receiver
    for s in frame.senders:
        d = np.linalg.norm(s.pose[:2, 3] - receiver.pose[:2, 3])
        assert 10.0 <= d <= 60.0
        assert s.cav_id in frame.gt.ids  # senders are GT objects for the others
    assert receiver.cav_id not in frame.gt.ids
    ground = SIMS[kind].terrain.height(receiver.pose[0, 3], receiver.pose[1, 3])
    assert abs(receiver.pose[2, 3] - ground - cfg.lidar_model.mount_height) < 1e-9
    assert len(frame.gt.kinds) == len(frame.gt.ids) == len(np.unique(frame.gt.ids))
    for agent, scan in zip(frame.agents, scans):
        vis = frame.gt.visibility[agent.cav_id]
        assert vis.shape == frame.gt.ids.shape
        expected = np.array([(scan.owner == i).sum() for i in frame.gt.ids])
        np.testing.assert_array_equal(vis, expected)
        if agent is not receiver:  # a sender is a GT object, but its own scan never hits itself
            assert vis[list(frame.gt.ids).index(agent.cav_id)] == 0
    assert frame.gt.points_any_agent().max() > 100


@pytest.mark.parametrize("kind", SCENARIOS)
def test_vehicle_sizes_tight_boxes_and_no_collisions(rendered, kind):
    cfg, scene, frame, scans = rendered[kind]
    for v in scene.vehicles:
        (l0, l1), (w0, w1), (h0, h1) = VEHICLE_SIZES[v.kind]
        l, w, h = v.size
        assert l0 - 1e-9 <= l <= l1 + 1e-9 and w0 - 1e-9 <= w <= w1 + 1e-9 and h0 - 1e-9 <= h <= h1 + 1e-9
    for v in scene.vehicles[:40]:  # the mesh fills its box; only the mirrors stick out of its sides
        lo, hi = v.mesh.bounds()
        l, w, h = v.size
        assert np.all(hi[:2] <= [l / 2 + 1e-6, w / 2 + 0.25]) and np.all(lo[:2] >= [-l / 2 - 1e-6, -w / 2 - 0.25])
        assert lo[2] >= -1e-6 and hi[2] <= h + 1e-6 and hi[0] - lo[0] >= 0.95 * l
    for t in (0.0, 0.9):
        boxes = np.stack(list(world_boxes(kind, t).values()))
        overlap = bev_intersection_area(boxes, boxes)
        np.fill_diagonal(overlap, 0.0)
        assert overlap.max() < 0.05, f"{kind}: vehicles collide at t={t}"


def test_sequences_move_at_10_hz_with_opv2v_timestamps():
    cfg = SimConfig(scenario="multilane", n_frames=3, seed=5, n_senders=1)
    frames = list(simulate_scenario(cfg))
    assert [f.timestamp for f in frames] == ["000068", "000070", "000072"]
    assert all(f.scenario == "multilane_5_000" for f in frames)
    r0, r1 = frames[0].receiver, frames[1].receiver
    assert 20.0 <= r0.speed <= 60.0
    step = np.linalg.norm(r1.pose[:2, 3] - r0.pose[:2, 3])
    assert step == pytest.approx(r0.speed / 3.6 * 0.1, rel=1e-6)
    scene = build_scenario(cfg)
    speeds = np.array([v.state(0.0)[3] * 3.6 for v in scene.vehicles])
    parked = np.array([v.parked for v in scene.vehicles])
    assert np.all(speeds[parked] == 0) and parked.sum() > 5
    assert np.all((speeds[~parked] >= 20 - 1e-9) & (speeds[~parked] <= 60 + 1e-9))


def test_intersection_has_crossing_traffic_and_red_light_queue():
    scene = build_scenario(SimConfig(scenario="intersection", seed=2, n_senders=1))
    moving = [v for v in scene.vehicles if not v.parked]
    headings = np.array([v.yaw for v in moving])
    crossing = np.abs(np.abs(headings) - np.pi / 2) < 1e-6
    assert crossing.sum() >= 4 and (~crossing).sum() >= 4
    receiver = scene.agents[0]
    far_future = receiver.state(60.0)
    assert far_future[3] == 0.0 and far_future[0] < 0  # stopped before the junction
    assert scene.relations[0] == "crossing"


def test_config_yaml_round_trip_and_bad_field(tmp_path):
    cfg = SimConfig(scenario="parking", lidar="hdl32", n_senders=3, sender_distance=(15, 40), seed=9, dropout=0.0)
    path = tmp_path / "sim.yaml"
    path.write_text(yaml.safe_dump(cfg.to_dict()))
    back = SimConfig.from_yaml(path)
    assert back.to_dict() == cfg.to_dict() and back.lidar_model.dropout == 0.0
    assert back.name == "parking_9_000"
    assert yaml.safe_load(yaml.safe_dump(cfg.settings()))["lidar_model"]["name"] == "hdl32"
    path.write_text(yaml.safe_dump({"scenario": "parking", "senders": 2}))
    with pytest.raises(DataError, match="senders"):
        SimConfig.from_yaml(path)
    with pytest.raises(ValueError, match="scenario"):
        SimConfig(scenario="highway")
    mixed = scenario_configs(dataclasses.replace(cfg, index=0), "mix", 4)
    assert [c.name for c in mixed] == ["multilane_9_000", "intersection_9_001", "parking_9_002", "multilane_9_003"]


def test_cli_writes_opv2v_layout_that_reads_back(tmp_path):
    from coff.cli import main
    from coff.data.opv2v import OPV2VDataset
    rc = main(["simulate", "--scenario", "parking", "--senders", "1", "--scenarios", "1", "--frames", "2",
               "--split", "validate", "--seed", "4", "--out", str(tmp_path)])
    assert rc == 0
    assert (tmp_path / "validate" / "parking_4_000" / "data_protocol.yaml").exists()
    frames = list(OPV2VDataset(tmp_path, "validate"))
    expected = list(simulate_scenario(SimConfig(scenario="parking", n_senders=1, n_frames=2, split="validate",
                                                seed=4)))
    assert [f.timestamp for f in frames] == ["000068", "000070"]
    for got, want in zip(frames, expected):
        assert [a.cav_id for a in got.agents] == [a.cav_id for a in want.agents]
        np.testing.assert_array_equal(got.receiver.points[:, :3], want.receiver.points[:, :3])
        np.testing.assert_allclose(got.receiver.points[:, 3], want.receiver.points[:, 3], atol=1 / 255)  # pcd uint8
        np.testing.assert_allclose(got.gt.boxes[np.argsort(got.gt.ids)], want.gt.boxes[np.argsort(want.gt.ids)],
                                   atol=1e-4)
        np.testing.assert_allclose(got.receiver.pose, want.receiver.pose, atol=1e-5)


def test_cli_config_file_sets_fields_and_flags_override(tmp_path):
    from coff.cli import main
    config = tmp_path / "sim.yaml"
    config.write_text(yaml.safe_dump({"scenario": "multilane", "n_frames": 1, "n_senders": 1, "seed": 1}))
    assert main(["simulate", "--config", str(config), "--seed", "2", "--scenarios", "2",
                 "--out", str(tmp_path / "out")]) == 0
    written = sorted(p.name for p in (tmp_path / "out" / "train").iterdir())
    assert written == ["multilane_2_000", "multilane_2_001"]
    stamps = sorted(p.name for p in (tmp_path / "out" / "train" / "multilane_2_000").rglob("*.pcd"))
    assert stamps == ["000068.pcd", "000068.pcd"]  # one frame, two agents


@pytest.mark.parametrize("kind", SCENARIOS)
def test_realistic_world_has_clutter_terrain_and_lossy_sensor(rendered, kind):
    cfg, scene, frame, scans = rendered[kind]
    sim = SIMS[kind]
    owners = np.concatenate([s.owner for s in scans])
    surfaces = np.concatenate([s.surface for s in scans])
    assert (owners == PERSON).sum() > 0 or kind == "parking"  # pedestrians and cyclists on the walkways
    assert (surfaces == material_code("foliage")).sum() > 100  # leaves, not smooth canopies
    paint = np.isin(surfaces, [material_code(p) for p in ("paint_black", "paint_grey", "paint_white")])
    assert (surfaces == material_code("glass")).sum() < 0.2 * paint.sum()  # glass mostly passes or drops
    z = sim.terrain.height(np.linspace(-30, 30, 61), np.full(61, 1.0))
    if kind != "parking":
        assert np.ptp(z) > 0.01  # camber and grade: the ground is not one plane
    rays = sim.grid.shape[0] * sim.grid.shape[1]
    assert len(frame.receiver.points) < 0.95 * rays  # rays are lost to range, incidence, sky and specular paint


def test_clean_world_is_flat_and_empty_and_keeps_the_layout():
    real = SimConfig(scenario="multilane", n_senders=1, n_frames=1, seed=8)
    clean = dataclasses.replace(real, world="clean")
    a, b = prepare(real), prepare(clean)
    assert [v.size.tobytes() for v in a.scene.vehicles] == [v.size.tobytes() for v in b.scene.vehicles]
    frame, scans = render_frame(b, 0)
    assert not (scans[0].owner == PERSON).any()
    ground = frame.receiver.points[scans[0].owner == GROUND]
    np.testing.assert_allclose(ground[:, 2], -clean.lidar_model.mount_height, atol=0.15)
    assert clean.to_dict()["world"] == "clean" and "world" not in real.to_dict()
    with pytest.raises(ValueError, match="world"):
        SimConfig(world="cartoon")
