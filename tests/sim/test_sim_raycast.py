"""Ray casting: analytic ranges, culling against brute force, occlusion, ground, point format."""
import numpy as np
import pytest

from coff.sim.actors import StaticBuilder, make_vehicle
from coff.sim.lidar import LidarModel
from coff.sim.raycast import (NO_HIT, STATIC, Geometry, RayGrid, _box_range, _cylinder_range, _spheroid_range,
                              cast_ranges, cast_scan)
from coff.sim.simulate import sensor_pose


def flat_lidar(**kw) -> LidarModel:
    """One horizontal beam, 1 degree azimuth step, no noise."""
    args = dict(name="flat", elevation_blocks=[[0.0, 0.0, 1]], azimuth_step_deg=1.0, max_range=100.0,
                min_range=0.5, mount_height=1.0, range_noise=0.0, dropout=0.0, intensity_noise=0.0)
    args.update(kw)
    return LidarModel(**args)


def ranges_at(geometry: Geometry, pose=None, lidar=None) -> np.ndarray:
    grid = RayGrid(lidar or flat_lidar())
    best, owner, _ = cast_ranges(grid, geometry, np.eye(4) if pose is None else pose)
    return best[0], owner[0]


def test_box_cylinder_spheroid_ranges_match_hand_computed_distances():
    pose = sensor_pose(0.0, 0.0, 0.0, 1.0)
    g = Geometry(boxes=[[10.0, 0.0, 1.0, 2.0, 2.0, 2.0, 0.0], [0.0, -10.0, 1.0, 2.0, 2.0, 2.0, np.pi / 4]],
                 box_owner=[5, 6], box_surface=[1, 1],
                 cylinders=[[-10.0, 0.0, 0.0, 3.0, 0.5]], cyl_owner=[STATIC], cyl_surface=[7],
                 spheroids=[[0.0, 10.0, 1.0, 2.0, 1.0]], sph_owner=[STATIC], sph_surface=[6])
    best, owner = ranges_at(g, pose)
    assert best[0] == pytest.approx(9.0) and owner[0] == 5            # face of the box at x = 9
    assert best[270] == pytest.approx(10.0 - np.sqrt(2.0)) and owner[270] == 6  # corner of the 45 deg box
    assert best[180] == pytest.approx(9.5)                              # cylinder wall
    assert best[90] == pytest.approx(8.0)                               # spheroid, horizontal radius 2
    assert np.isinf(best[45]) and owner[45] == NO_HIT                   # a horizontal ray never meets the ground


def test_sensor_yaw_rotates_the_scan():
    g = Geometry(boxes=[[10.0, 0.0, 1.0, 2.0, 2.0, 2.0, 0.0]], box_owner=[5], box_surface=[1])
    best, _ = ranges_at(g, sensor_pose(0.0, 0.0, np.pi / 2, 1.0))  # facing +y: the box is to the right
    assert best[270] == pytest.approx(9.0) and np.isinf(best[0])


def random_geometry(rng, n=25) -> Geometry:
    boxes = np.column_stack([rng.uniform(-40, 40, (n, 2)), rng.uniform(0.5, 3, n), rng.uniform(1, 8, (n, 3)),
                             rng.uniform(-np.pi, np.pi, n)])
    cyl = np.column_stack([rng.uniform(-40, 40, (n, 2)), np.zeros(n), rng.uniform(1, 6, n), rng.uniform(0.1, 1, n)])
    sph = np.column_stack([rng.uniform(-40, 40, (n, 2)), rng.uniform(2, 6, n), rng.uniform(0.5, 3, n),
                           rng.uniform(0.5, 2, n)])
    ids = np.arange(n)
    return Geometry(boxes=boxes, box_owner=ids, box_surface=np.ones(n), cylinders=cyl, cyl_owner=ids + n,
                    cyl_surface=np.full(n, 7), spheroids=sph, sph_owner=ids + 2 * n, sph_surface=np.full(n, 6))


def test_culled_cast_equals_brute_force_over_every_ray():
    rng = np.random.default_rng(0)
    g = random_geometry(rng)
    lidar = LidarModel.load("vlp16")
    grid = RayGrid(lidar)
    pose = sensor_pose(3.0, -2.0, 0.7, lidar.mount_height)
    best, owner, _ = cast_ranges(grid, g, pose)
    # Brute force in the sensor frame: every primitive against every ray, no culling.
    inv = np.linalg.inv(pose)
    c, s, h = np.cos(0.7), np.sin(0.7), lidar.mount_height
    dx, dy, dz = grid.dx, grid.dy, grid.dz
    cands = [grid.ground_range(h)]
    with np.errstate(divide="ignore", invalid="ignore"):  # parallel rays give inf / nan, masked by the helpers
        for b in g.boxes:
            centre = inv[:3, :3] @ b[:3] + inv[:3, 3]
            cands.append(_box_range(dx, dy, dz, centre, b[3:6], b[6] - 0.7))
        for cx, cy, z0, z1, r in g.cylinders:
            p = inv[:3, :3] @ [cx, cy, 0] + inv[:3, 3]
            cands.append(_cylinder_range(dx, dy, dz, p[0], p[1], z0 - h, z1 - h, r))
        for cx, cy, cz, rh, rv in g.spheroids:
            p = inv[:3, :3] @ [cx, cy, cz] + inv[:3, 3]
            cands.append(_spheroid_range(dx, dy, dz, p[0], p[1], p[2], rh, rv))
    stack = np.stack(cands)
    expected = stack.min(0)
    close = expected < lidar.max_range
    np.testing.assert_allclose(best[close], expected[close], rtol=1e-9, atol=1e-9)
    expected_owner = np.concatenate([[NO_HIT], g.box_owner, g.cyl_owner, g.sph_owner])[stack.argmin(0)]
    assert (owner[close] == expected_owner[close]).mean() > 0.999  # ties between touching primitives aside
    assert (owner >= 0).sum() > 500  # the scene is really hit


def test_level_pose_is_required():
    tilted = sensor_pose(0, 0, 0, 1.8)
    tilted[:3, :3] = [[np.cos(0.1), 0, np.sin(0.1)], [0, 1, 0], [-np.sin(0.1), 0, np.cos(0.1)]]
    with pytest.raises(ValueError, match="level"):
        cast_ranges(RayGrid(flat_lidar()), Geometry(), tilted)


def test_empty_scene_gives_ground_at_minus_mount_height_float32_points_in_range():
    lidar = LidarModel.load("vlp16")
    scan = cast_scan(RayGrid(lidar), Geometry(), sensor_pose(5, 5, 1.0, lidar.mount_height),
                     np.random.default_rng(0))
    pts = scan.points
    assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 4
    assert abs(np.median(pts[:, 2]) + lidar.mount_height) < 0.01
    assert np.all(np.abs(pts[:, 2] + lidar.mount_height) < 0.1)
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert r.min() >= lidar.min_range - 0.1 and r.max() <= lidar.max_range + 0.1
    assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))
    # 8 downward beams of 1800 columns, minus ~7 % dropout (the -1 deg beam reaches past 100 m).
    assert 0.85 * 7 * 1800 < len(pts) < 7 * 1800
    assert np.all(scan.owner == NO_HIT)


def test_car_behind_a_car_and_behind_a_building_gets_almost_no_points():
    rng = np.random.default_rng(1)
    lidar = LidarModel.load("vlp16")
    near = make_vehicle(rng, 1, "car", 10.0, 0.0, 0.0, length=4.5)
    hidden = make_vehicle(rng, 2, "car", 18.0, 0.0, 0.0, length=4.5, max_height=near.size[2])
    behind_wall = make_vehicle(rng, 3, "car", 0.0, 25.0, np.pi / 2)
    static = StaticBuilder()
    static.building(-6.0, 12.0, 6.0, 16.0, 10.0)
    scene = Geometry.concat([static.geometry(), near.geometry(0), hidden.geometry(0), behind_wall.geometry(0)])
    scan = cast_scan(RayGrid(lidar), scene, sensor_pose(0, 0, 0, lidar.mount_height), rng)
    counts = {vid: int((scan.owner == vid).sum()) for vid in (1, 2, 3)}
    assert counts[1] > 50
    assert counts[2] <= 2  # only rays skimming over the roof of the near car could reach it
    assert counts[3] == 0
    # Without the occluders both are well seen.
    alone = Geometry.concat([hidden.geometry(0), behind_wall.geometry(0)])
    scan = cast_scan(RayGrid(lidar), alone, sensor_pose(0, 0, 0, lidar.mount_height), rng)
    assert (scan.owner == 2).sum() > 20 and (scan.owner == 3).sum() > 10


def test_noise_and_dropout_follow_the_model():
    lidar = flat_lidar(range_noise=0.02, dropout=0.1)
    pose = sensor_pose(0.0, 0.0, 0.0, 1.0)
    # A sensor inside a box does not see it (only entries count), so surround it with a ring of walls.
    inside = Geometry(boxes=[[0.0, 0.0, 1.0, 40.0, 40.0, 4.0, 0.0]], box_owner=[STATIC], box_surface=[3])
    static = StaticBuilder()
    for a in np.arange(0, 360, 10):
        x, y = 20 * np.cos(np.radians(a)), 20 * np.sin(np.radians(a))
        static.wall(x - 5 * np.sin(np.radians(a)), y + 5 * np.cos(np.radians(a)),
                    x + 5 * np.sin(np.radians(a)), y - 5 * np.cos(np.radians(a)), 4.0, thickness=0.01)
    assert len(cast_scan(RayGrid(lidar), inside, pose, np.random.default_rng(0)).points) == 0
    grid = RayGrid(lidar)
    clean, _, _ = cast_ranges(grid, static.geometry(), pose)
    scans = [cast_scan(grid, static.geometry(), pose, np.random.default_rng(s)) for s in range(20)]
    kept = np.mean([len(s.points) for s in scans]) / np.isfinite(clean).sum()
    assert np.isfinite(clean).all()
    assert kept == pytest.approx(0.9, abs=0.02)
    pts = np.concatenate([s.points for s in scans])
    r = np.linalg.norm(pts[:, :3], axis=1)
    az = np.round(np.degrees(np.arctan2(pts[:, 1], pts[:, 0]))).astype(int) % 360
    err = r - clean[0, az]
    assert np.std(err) == pytest.approx(0.02, rel=0.2)
