"""Ray casting against triangle meshes (Embree) and the sensor physics of coff.sim.raycast.

Every expectation here comes from outside the code under test: a numpy Moller-Trumbore brute force
for the ranges, hand-computed geometry (plane intersections, incidence cosines) for the known
answers, and the detection / noise formulas of the module docstring evaluated in the test for the
statistics (compared with binomial / sampling tolerances).
"""
import numpy as np
import pytest

from coff.geometry.transforms import pose_to_matrix
from coff.sim import mesh
from coff.sim.lidar import LIDAR_DIR, LidarModel
from coff.sim.materials import MATERIALS, REFLECTIVITY, TRANSMIT, material_code
from coff.sim.mesh import GROUND, STATIC, Mesh
from coff.sim.raycast import RayGrid, World, cast_ranges, cast_scan
from coff.sim.simulate import sensor_pose

CONCRETE = material_code("concrete")
WHITE = material_code("paint_white")
BLACK = material_code("paint_black")
GLASS = material_code("glass")
ASPHALT = material_code("asphalt")


def lidar(**kw) -> LidarModel:
    """A purpose-built LiDAR: one horizontal beam, 1 degree step, every random effect off."""
    args = dict(name="test", elevation_blocks=[[0.0, 0.0, 1]], azimuth_step_deg=1.0, max_range=300.0,
                min_range=0.5, mount_height=1.8, range_noise=0.0, dropout=0.0, intensity_noise=0.0,
                beam_divergence_mrad=0.0)
    args.update(kw)
    return LidarModel(**args)


def rng(seed=0):
    return np.random.default_rng(seed)


def origin_pose(yaw=0.0, height=0.0):
    return sensor_pose(0.0, 0.0, yaw, height)


def ground(size=400.0) -> Mesh:
    return mesh.box((size, size, 1.0), centre=(0.0, 0.0, -0.5), material=ASPHALT, owner=GROUND)


def wall(x, width=60.0, height=60.0, material=CONCRETE, owner=STATIC, yaw=0.0) -> Mesh:
    """A flat wall (two triangles) through (x, 0, 0) facing the sensor, its normal (-cos yaw, -sin yaw, 0)."""
    c, s = np.cos(yaw), np.sin(yaw)
    centre = np.array([x, 0.0, 0.0])
    along = np.array([-s, c, 0.0]) * width / 2  # towards the sensor's left when yaw = 0
    up = np.array([0.0, 0.0, height / 2])
    corners = [centre + along - up, centre - along - up, centre - along + up, centre + along + up]
    panel = mesh.quad(corners, material=material, owner=owner)
    assert np.allclose(panel.normals()[0], [-c, -s, 0.0])
    return panel


def p_detect(model: LidarModel, reflectivity, drop, r, cos, retro=False):
    """The detection probability as the module docstring defines it, written out independently."""
    gain = 1.0 if retro else np.asarray(cos) ** model.incidence_exponent
    signal = reflectivity * gain / np.asarray(r) ** 2
    threshold = model.detect_reflectivity / model.detect_range ** 2
    z = np.log(signal / threshold) / model.detect_softness
    return (1 - model.dropout) * (1 - drop) / (1 + np.exp(-z))


def world_directions(grid: RayGrid, yaw=0.0) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return grid.directions @ R.T


def assert_binomial(count, expected_p, n=None, sigmas=4.5):
    """``count`` successes against probabilities ``expected_p`` (one per trial) within a few sigma."""
    p = np.asarray(expected_p, dtype=np.float64)
    if p.ndim == 0:
        p = np.full(n, float(p))
    mean, sd = p.sum(), np.sqrt((p * (1 - p)).sum())
    assert abs(count - mean) <= sigmas * sd + 1.0, (count, mean, sd)


# --------------------------------------------------------------------------------------------------
# 1. Embree against a brute-force Moller-Trumbore oracle
# --------------------------------------------------------------------------------------------------

def moller_trumbore(origin: np.ndarray, directions: np.ndarray, triangles: np.ndarray):
    """(N,) nearest hit distance (inf: none) and (N,) face index of every ray, float64 brute force."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    e1, e2 = b - a, c - a  # (F, 3)
    d = directions[:, None, :]  # (N, 1, 3)
    p = np.cross(d, e2[None])  # (N, F, 3)
    det = np.einsum("nfk,fk->nf", p, e1)
    ok = np.abs(det) > 1e-12
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    s = origin[None, :] - a  # (F, 3)
    u = np.einsum("nfk,fk->nf", p, s) * inv
    q = np.cross(s, e1)  # (F, 3)
    v = np.einsum("nk,fk->nf", directions, q) * inv
    t = np.einsum("fk,fk->f", e2, q)[None, :] * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
    t = np.where(hit, t, np.inf)
    face = np.argmin(t, axis=1)
    best = t[np.arange(len(t)), face]
    return best, np.where(np.isfinite(best), face, -1)


def random_scene(seed: int) -> Mesh:
    r = np.random.default_rng(seed)
    parts = [ground()]
    vid = 0
    for _ in range(6):
        rad, ang = r.uniform(4, 30), r.uniform(0, 2 * np.pi)
        size = r.uniform([1, 1, 0.5], [5, 3, 4])
        parts.append(mesh.box(size, centre=(rad * np.cos(ang), rad * np.sin(ang), r.uniform(0, 2.5)),
                              yaw=r.uniform(-np.pi, np.pi), owner=vid))
        vid += 1
    for _ in range(4):
        rad, ang = r.uniform(4, 30), r.uniform(0, 2 * np.pi)
        x, y = rad * np.cos(ang), rad * np.sin(ang)
        top = np.array([x, y, 0.0]) + r.normal(0, 0.5, 3) + [0, 0, r.uniform(2, 6)]
        parts.append(mesh.cylinder((x, y, 0.0), top, radius=r.uniform(0.2, 1.0), owner=vid))
        vid += 1
    for _ in range(4):
        rad, ang = r.uniform(4, 30), r.uniform(0, 2 * np.pi)
        parts.append(mesh.ellipsoid((rad * np.cos(ang), rad * np.sin(ang), r.uniform(1, 4)),
                                    r.uniform(0.5, 3.0, 3), owner=vid))
        vid += 1
    return Mesh.concat(parts)


@pytest.mark.parametrize("seed", [0, 1])
def test_embree_ranges_match_moller_trumbore_brute_force(seed):
    scene = random_scene(seed)
    model = lidar(elevation_blocks=[[5.0, -15.0, 11]], azimuth_step_deg=2.0)
    grid = RayGrid(model)
    yaw = 0.3 + seed
    pose = sensor_pose(0.7, -0.4, yaw, 1.8)
    best, owner, material = cast_ranges(grid, World(static=scene), pose)
    assert best.shape == owner.shape == material.shape == grid.shape == (11, 180)

    oracle_t, oracle_face = moller_trumbore(pose[:3, 3], world_directions(grid, yaw).reshape(-1, 3),
                                            scene.triangles())
    oracle_t = oracle_t.reshape(grid.shape)
    hit = np.isfinite(oracle_t)
    assert hit.mean() > 0.5  # the ground and the objects are in view
    assert (scene.owner[oracle_face[hit.ravel()]] >= 0).sum() > 50  # and many rays meet an object
    np.testing.assert_array_equal(np.isfinite(best), hit)
    np.testing.assert_allclose(best[hit], oracle_t[hit], atol=1e-4, rtol=0)
    oracle_owner = np.where(hit.ravel(), scene.owner[oracle_face], GROUND).reshape(grid.shape)
    assert (owner == oracle_owner).mean() > 0.999


# --------------------------------------------------------------------------------------------------
# 2. Known answers
# --------------------------------------------------------------------------------------------------

def test_box_face_at_9_m_is_seen_at_range_9_and_at_9_over_cos_off_axis():
    grid = RayGrid(lidar())
    world = World(static=mesh.box((2.0, 20.0, 10.0), centre=(10.0, 0.0, 0.0), owner=4))
    best, owner, _ = cast_ranges(grid, world, origin_pose())
    assert best[0, 0] == pytest.approx(9.0, abs=1e-5)
    assert owner[0, 0] == 4
    for deg in (10, 30, -20):
        assert best[0, deg % 360] == pytest.approx(9.0 / np.cos(np.radians(deg)), abs=1e-4)
    assert np.isinf(best[0, 180])  # nothing behind
    scan = cast_scan(grid, world, origin_pose(), rng(), noise=False)
    ahead = scan.points[np.argmin(np.abs(np.arctan2(scan.points[:, 1], scan.points[:, 0])))]
    np.testing.assert_allclose(ahead[:3], [9.0, 0.0, 0.0], atol=1e-5)


def test_sensor_yaw_rotates_the_scan():
    grid = RayGrid(lidar())
    world = World(static=mesh.box((2.0, 20.0, 10.0), centre=(10.0, 0.0, 0.0)))
    best, _, _ = cast_ranges(grid, world, origin_pose(yaw=np.pi / 2))
    # Facing +y, the box (world +x) is on the sensor's right: azimuth -90 deg = column 270.
    assert best[0, 270] == pytest.approx(9.0, abs=1e-5)
    assert np.isinf(best[0, 0]) and np.isinf(best[0, 90])
    unrotated, _, _ = cast_ranges(grid, world, origin_pose())
    np.testing.assert_allclose(np.roll(unrotated[0], -90), best[0], atol=1e-4)
    scan = cast_scan(grid, world, origin_pose(yaw=np.pi / 2), rng(), noise=False)
    nearest = scan.points[np.argmin(np.linalg.norm(scan.points[:, :3], axis=1))]
    np.testing.assert_allclose(nearest[:3], [0.0, -9.0, 0.0], atol=1e-5)


@pytest.mark.parametrize("pose6", [[0, 0, 1.8, 0, 30, 5], [0, 0, 1.8, 3, 0, 0]])  # pitch, roll
def test_a_tilted_pose_is_refused(pose6):
    grid = RayGrid(lidar())
    world = World(static=ground())
    with pytest.raises(ValueError, match="level"):
        cast_ranges(grid, world, pose_to_matrix(pose6))
    with pytest.raises(ValueError, match="level"):
        cast_scan(grid, world, pose_to_matrix(pose6), rng())


def test_empty_world_gives_ground_points_at_minus_mount_height():
    model = lidar(elevation_blocks=[[-5.0, -25.0, 5]], azimuth_step_deg=2.0, max_range=15.0, min_range=1.0,
                  range_noise=0.02, dropout=0.02, intensity_noise=0.15, beam_divergence_mrad=3.0)
    grid = RayGrid(model)
    world = World(static=ground())
    pose = sensor_pose(3.0, -2.0, 0.4, model.mount_height)
    for noise in (False, True):
        scan = cast_scan(grid, world, pose, rng(), noise=noise)
        pts = scan.points
        assert pts.dtype == np.float32 and pts.ndim == 2 and pts.shape[1] == 4
        assert len(scan.owner) == len(scan.surface) == len(pts)
        assert np.all(scan.owner == GROUND) and np.all(scan.surface == ASPHALT)
        assert np.all((pts[:, 3] >= 0) & (pts[:, 3] <= 1))
        r = np.linalg.norm(pts[:, :3], axis=1)
        assert np.all((r >= model.min_range) & (r <= model.max_range))
        np.testing.assert_allclose(pts[:, 2], -model.mount_height, atol=0.15 if noise else 1e-4)
        # The -5 deg beam meets the ground at 1.8 / sin 5 = 20.7 m > max_range: none of it comes back;
        # the -10 deg beam at 10.4 m does.
        elevation = np.degrees(np.arcsin(-pts[:, 2] / r))
        assert not np.any(np.abs(elevation - 5.0) < 1.0)
        if not noise:
            assert np.sum(np.abs(elevation - 10.0) < 0.1) == grid.shape[1]
            np.testing.assert_allclose(r[np.abs(elevation - 10.0) < 0.1], 1.8 / np.sin(np.radians(10)), atol=1e-4)
            # Intensity = asphalt reflectivity x cos(incidence)^k, incidence from vertical = 90 - elevation.
            np.testing.assert_allclose(pts[:, 3], REFLECTIVITY[ASPHALT] * np.sin(np.radians(elevation)) ** 0.5,
                                       atol=1e-4)
    assert len(cast_scan(grid, world, pose, rng(), noise=True).points) < 4 * grid.shape[1]  # dropout happens


# --------------------------------------------------------------------------------------------------
# 3. Occlusion
# --------------------------------------------------------------------------------------------------

def car(x, y=0.0, vid=0) -> Mesh:
    return mesh.box((4.5, 1.8, 1.5), centre=(x, y, 0.75), material=material_code("paint_grey"), owner=vid)


def owner_counts(scan, *ids):
    return [int(np.sum(scan.owner == i)) for i in ids]


def test_occlusion_car_behind_car_and_car_behind_building():
    model = lidar(elevation_blocks=[[2.0, -15.0, 18]], azimuth_step_deg=0.5)
    grid = RayGrid(model)
    pose = sensor_pose(0.0, 0.0, 0.0, 1.4)  # below the cars' roofs (1.5 m)
    alone = cast_scan(grid, World(static=Mesh.concat([ground(), car(18.0, vid=2), car(-25.0, vid=3)])), pose,
                      rng(), noise=False)
    seen2, seen3 = owner_counts(alone, 2, 3)
    assert seen2 > 50 and seen3 > 20
    hidden = Mesh.concat([ground(), car(10.0, vid=1), car(18.0, vid=2),
                          mesh.box((6.0, 12.0, 10.0), centre=(-12.0, 0.0, 5.0), material=material_code("facade")),
                          car(-25.0, vid=3)])
    occluded = cast_scan(grid, World(static=hidden), pose, rng(), noise=False)
    front, behind, behind_building = owner_counts(occluded, 1, 2, 3)
    assert front > 50
    assert behind < 0.05 * seen2  # at most the roof edge above the front car
    assert behind_building == 0


# --------------------------------------------------------------------------------------------------
# 4. Physics
# --------------------------------------------------------------------------------------------------

def fan_lidar(**kw) -> LidarModel:
    """21 beams 0.1 deg apart, 0.1 deg columns: many rays on a small patch of wall."""
    args = dict(elevation_blocks=[[1.0, -1.0, 21]], azimuth_step_deg=0.1)
    args.update(kw)
    return lidar(**args)


def wall_rays(grid, world, owner, pose=None):
    """Noise-free range and world direction of every ray that meets ``owner``."""
    pose = origin_pose() if pose is None else pose
    best, who, _ = cast_ranges(grid, world, pose)
    hit = who == owner
    return best[hit], grid.directions[hit]


def test_detection_black_wall_returns_fewer_than_white_as_the_signal_model_says():
    model = fan_lidar(detect_range=50.0, dropout=0.02)
    grid = RayGrid(model)
    counts = {}
    for name, code in (("white", WHITE), ("black", BLACK)):
        world = World(static=wall(40.0, width=4.0, height=4.0, material=code, owner=9))
        r, d = wall_rays(grid, world, 9)
        assert len(r) > 500
        scan = cast_scan(grid, world, origin_pose(), rng(1), noise=True)
        counts[name] = int(np.sum(scan.owner == 9))
        expected = p_detect(model, MATERIALS[code].reflectivity, MATERIALS[code].drop, r, np.abs(d[:, 0]))
        assert_binomial(counts[name], expected)
    assert counts["black"] < 0.6 * counts["white"]


def test_a_wall_far_beyond_detect_range_returns_few():
    model = fan_lidar(detect_range=50.0, dropout=0.0)
    grid = RayGrid(model)
    near = World(static=wall(30.0, width=4.0, height=3.0, owner=9))
    far = World(static=wall(200.0, width=30.0, height=20.0, owner=9))
    r_near, _ = wall_rays(grid, near, 9)
    r_far, d_far = wall_rays(grid, far, 9)
    n_near = np.sum(cast_scan(grid, near, origin_pose(), rng(2)).owner == 9)
    n_far = np.sum(cast_scan(grid, far, origin_pose(), rng(2)).owner == 9)
    assert n_near > 0.9 * len(r_near)
    assert n_far < 0.1 * len(r_far)
    assert_binomial(n_far, p_detect(model, REFLECTIVITY[CONCRETE], 0.0, r_far, np.abs(d_far[:, 0])))


def test_grazing_incidence_returns_fewer_than_facing_the_sensor():
    model = fan_lidar(detect_range=50.0, dropout=0.0)
    grid = RayGrid(model)
    yaw = np.radians(80.0)  # the wall's normal is 80 deg off the rays
    normal = np.array([-np.cos(yaw), -np.sin(yaw), 0.0])
    facing = World(static=wall(45.0, width=4.0, height=3.0, owner=9))
    grazing = World(static=wall(45.0, width=20.0, height=3.0, owner=9, yaw=yaw))
    r_f, d_f = wall_rays(grid, facing, 9)
    r_g, d_g = wall_rays(grid, grazing, 9)
    np.testing.assert_allclose(r_g, 45.0 * np.cos(yaw) / np.abs(d_g @ normal), rtol=1e-5)  # plane range
    assert np.median(r_g) == pytest.approx(45.0, rel=0.05)
    frac = {}
    for name, world, r, cos in (("facing", facing, r_f, np.abs(d_f[:, 0])),
                                ("grazing", grazing, r_g, np.abs(d_g @ normal))):
        n = np.sum(cast_scan(grid, world, origin_pose(), rng(3)).owner == 9)
        assert_binomial(n, p_detect(model, REFLECTIVITY[CONCRETE], 0.0, r, cos))
        frac[name] = n / len(r)
    assert frac["grazing"] < frac["facing"] - 0.15


def glass_scene():
    pane = mesh.quad([[10.0, 3.0, -3.0], [10.0, -3.0, -3.0], [10.0, -3.0, 3.0], [10.0, 3.0, 3.0]],
                     material=GLASS, owner=5)
    return World(static=Mesh.concat([pane, wall(20.0, width=40.0, height=20.0, owner=6)]))


def test_glass_lets_its_transmit_share_through():
    model = fan_lidar(detect_range=1e4, dropout=0.0)  # the wall behind always returns
    grid = RayGrid(model)
    world = glass_scene()
    best, who, _ = cast_ranges(grid, world, origin_pose())
    through_pane = np.abs(np.arctan2(grid.directions[..., 1], grid.directions[..., 0])) < np.arctan(3 / 10)
    n = int(through_pane.sum())
    assert n > 1000
    assert np.all(who[through_pane] == 6)  # cast_ranges: glass (transmit >= 0.5) is passed
    np.testing.assert_allclose(best[through_pane], 20.0 / np.abs(grid.directions[through_pane][:, 0]), rtol=1e-5)

    clean = cast_scan(grid, world, origin_pose(), rng(), noise=False)
    behind = np.abs(np.arctan2(clean.points[:, 1], clean.points[:, 0])) < np.arctan(3 / 10)
    assert np.sum(clean.owner == 5) == 0 and np.sum((clean.owner == 6) & behind) == n

    noisy = cast_scan(grid, world, origin_pose(), rng(4), noise=True)
    behind = np.abs(np.arctan2(noisy.points[:, 1], noisy.points[:, 0])) < np.arctan(3 / 10)
    passed = int(np.sum((noisy.owner == 6) & behind))
    assert_binomial(passed, TRANSMIT[GLASS], n=n)
    # The rest stop on the glass, which returns only (1 - drop) of them.
    assert_binomial(int(np.sum(noisy.owner == 5)), (1 - TRANSMIT[GLASS]) * (1 - MATERIALS[GLASS].drop), n=n)


@pytest.mark.parametrize("retro", ["plate", "sign"])
def test_retro_reflector_is_bright_at_grazing_incidence_and_diffuse_is_dim(retro):
    model = fan_lidar(detect_range=1e4)
    grid = RayGrid(model)
    yaw = np.radians(75.0)
    normal = np.array([-np.cos(yaw), -np.sin(yaw), 0.0])
    code = material_code(retro)
    reflectivity = REFLECTIVITY.copy()
    reflectivity[CONCRETE] = reflectivity[code]  # the diffuse twin is as bright at normal incidence
    for material in (code, CONCRETE):
        world = World(static=wall(8.0, width=6.0, height=2.0, material=material, owner=9, yaw=yaw),
                      reflectivity=reflectivity)
        scan = cast_scan(grid, world, origin_pose(), rng(), noise=False)
        pts = scan.points[scan.owner == 9]
        assert len(pts) > 100
        u = pts[:, :3] / np.linalg.norm(pts[:, :3], axis=1, keepdims=True)
        cos = np.abs(u @ normal)
        assert np.all(cos < 0.45)  # grazing: 66..79 deg from the normal
        expected = reflectivity[code] * (1.0 if material == code else cos ** model.incidence_exponent)
        np.testing.assert_allclose(pts[:, 3], expected, atol=1e-4)
        if material == code:
            bright = np.median(pts[:, 3])
            noisy = cast_scan(grid, world, origin_pose(), rng(5), noise=True)
            assert np.median(noisy.points[noisy.owner == 9, 3]) == pytest.approx(reflectivity[code], abs=0.03)
        else:
            dim = np.median(pts[:, 3])
    assert bright == pytest.approx(reflectivity[code], abs=1e-4) and dim < 0.6 * bright


def test_own_body_shadows_the_rays_that_meet_it():
    model = lidar(elevation_blocks=[[-10.0, -40.0, 7]], azimuth_step_deg=2.0, min_range=0.5)
    grid = RayGrid(model)
    body = mesh.box((4.5, 1.8, 1.5), centre=(0.0, 0.0, 0.75), owner=7)
    world = World(static=Mesh.concat([ground(), body]))
    pose = sensor_pose(0.0, 0.0, 0.0, model.mount_height)
    best, who, _ = cast_ranges(grid, world, pose)
    on_body = who == 7
    seen_body = on_body & (best >= model.min_range)  # the steepest beam meets the roof nearer than min_range
    assert 50 < on_body.sum() < on_body.size
    shadowed, _, _ = cast_ranges(grid, world, pose, exclude_owner=7)
    assert np.all(np.isinf(shadowed[on_body]))
    np.testing.assert_array_equal(shadowed[~on_body], best[~on_body])
    with_body = cast_scan(grid, world, pose, rng(), noise=False)
    assert np.sum(with_body.owner == 7) == seen_body.sum() < on_body.sum()
    scan = cast_scan(grid, world, pose, rng(), noise=False, exclude_owner=7)
    assert np.sum(scan.owner == 7) == 0
    assert len(scan.points) == (~on_body).sum()  # nothing comes back from behind the body
    # No ground point under the body's shadow: the nearest ground return is past the roof's edge.
    under = (np.abs(scan.points[:, 0]) < 2.25 - 1e-3) & (np.abs(scan.points[:, 1]) < 0.9 - 1e-3)
    assert not under.any()
    noisy = cast_scan(grid, world, pose, rng(), noise=True, exclude_owner=7)
    assert np.sum(noisy.owner == 7) == 0


def test_mixed_pixels_between_a_box_edge_and_the_wall_behind():
    base = dict(elevation_blocks=[[2.0, -2.0, 21]], azimuth_step_deg=0.5, detect_range=1e4)
    box = mesh.box((1.0, 2.0, 10.0), centre=(10.5, 0.0, 0.0), owner=1)  # near face at 10 m
    world = World(static=Mesh.concat([box, wall(30.0, width=30.0, height=20.0, owner=2)]))

    def between(scan):
        pts = scan.points[:, :3]
        r = np.linalg.norm(pts, axis=1)
        u = pts / r[:, None]
        near = 10.0 / np.abs(u[:, 0])
        far = 30.0 / np.abs(u[:, 0])
        return (r > near + 1.0) & (r < far - 1.0)  # 1 m: many sigma of footprint noise

    sharp = cast_scan(RayGrid(lidar(**base, beam_divergence_mrad=20.0)), world, origin_pose(), rng(), noise=False)
    assert not between(sharp).any()
    no_beam = cast_scan(RayGrid(lidar(**base, beam_divergence_mrad=0.0)), world, origin_pose(), rng(6))
    assert not between(no_beam).any()
    grid = RayGrid(lidar(**base, beam_divergence_mrad=20.0))  # beam wider than a column: share 0.5
    mixed = cast_scan(grid, world, origin_pose(), rng(6))
    m = between(mixed)
    # Edge rays: the wall column beside each of the box's two sides, one per beam.
    assert_binomial(int(m.sum()), 0.5, n=2 * grid.shape[0])
    assert m.sum() > 5
    # They lie on the wall-side neighbour of the box edge, along their ray.
    az = np.degrees(np.arctan2(mixed.points[m, 1], mixed.points[m, 0]))
    edge = np.degrees(np.arctan(1.0 / 10.0))
    assert np.all(np.abs(np.abs(az) - edge) < 0.6)


@pytest.mark.parametrize("yaw_deg,divergence", [(0.0, 0.0), (60.0, 3.0)])
def test_range_noise_sigma_matches_range_noise_and_beam_footprint(yaw_deg, divergence):
    model = fan_lidar(range_noise=0.05, dropout=0.0, detect_range=1e4, beam_divergence_mrad=divergence,
                      elevation_blocks=[[3.0, -3.0, 61]])
    grid = RayGrid(model)
    yaw = np.radians(yaw_deg)
    normal = np.array([-np.cos(yaw), -np.sin(yaw), 0.0])
    d0 = 20.0 * np.cos(yaw)  # the plane's distance from the sensor
    world = World(static=wall(20.0, width=10.0 / max(np.cos(yaw), 0.2), height=4.0, owner=9, yaw=yaw))
    scan = cast_scan(grid, world, origin_pose(), rng(7))
    pts = scan.points[scan.owner == 9, :3].astype(np.float64)
    assert len(pts) > 3000
    r = np.linalg.norm(pts, axis=1)
    u = pts / r[:, None]
    cos = np.abs(u @ normal)
    true = d0 / cos
    residual = r - true
    tan = np.sqrt(1 - cos ** 2) / cos
    sigma = np.hypot(model.range_noise, 0.5e-3 * divergence * true * tan)
    assert np.mean(residual) == pytest.approx(0.0, abs=4 * sigma.mean() / np.sqrt(len(r)))
    assert np.std(residual / sigma) == pytest.approx(1.0, abs=0.05)
    if divergence:
        assert np.std(residual) > 1.3 * model.range_noise  # the footprint widens it


def moving_box_world(v, t0=0.0, still=False):
    shape = mesh.box((30.0, 1.0, 6.0), centre=(0.0, 10.5, 0.0), owner=3)

    def moving(t):
        m = shape.transformed(0.0, (0.0 if still else v[0] * t, 0.0, 0.0))
        return m, np.tile(np.zeros(3) if still else np.asarray(v, dtype=np.float64), (m.n_faces, 1))
    return World(static=Mesh(), moving=moving)


def column_of(points, grid):
    az = np.arctan2(points[:, 1], points[:, 0])
    return np.round(az / grid.az_step).astype(int) % grid.shape[1]


def test_moving_object_is_shifted_by_its_velocity_times_the_sector_time():
    grid = RayGrid(lidar(azimuth_step_deg=1.0, sweep_sectors=8))
    assert np.allclose(grid.sector_time, (np.arange(8) - 3.5) / 80.0)
    assert np.all(np.abs(grid.sector_time[grid.sector] - grid.fire_time) <= 0.5 / 80.0 + 1e-12)
    assert grid.fire_time[90] == pytest.approx(-0.025)  # clockwise head: the left fires before +x
    v = np.array([10.0, 0.0, 0.0])
    still = cast_scan(grid, moving_box_world(v, still=True), origin_pose(), rng(), noise=False)
    moved = cast_scan(grid, moving_box_world(v), origin_pose(), rng(), noise=False)
    assert len(still.points) == len(moved.points) > 60
    assert np.all(moved.owner == 3)
    dt = grid.sector_time[grid.sector[column_of(still.points, grid)]]
    assert len(np.unique(dt)) >= 3  # the box spans several sectors
    np.testing.assert_allclose(moved.points[:, :3] - still.points[:, :3], dt[:, None] * v, atol=1e-4)
    # The moving mesh is taken at the frame's time t: at t = 1 s the box is 10 m further on.
    later = cast_scan(grid, moving_box_world(v), origin_pose(), rng(), noise=False, t=1.0)
    assert np.all(later.points[:, 0] > still.points[:, 0].min() + 5.0)


def test_moving_sensor_starts_each_sector_where_it_is():
    grid = RayGrid(lidar(azimuth_step_deg=1.0, sweep_sectors=8))
    world = World(static=mesh.box((80.0, 1.0, 6.0), centre=(0.0, 10.5, 0.0)))  # a wall along the motion
    v = 10.0
    still = cast_scan(grid, world, origin_pose(), rng(), noise=False)
    moving = cast_scan(grid, world, origin_pose(), rng(), noise=False, pose_at=lambda dt: sensor_pose(v * dt, 0, 0, 0))
    assert len(still.points) == len(moving.points) > 100
    dt = grid.sector_time[grid.sector[column_of(still.points, grid)]]
    assert len(np.unique(dt)) >= 3
    # Each ray leaves from the sensor's position v * dt and is reported in the sensor frame of that
    # moment: a wall along the motion looks the same from every position, so nothing moves.
    np.testing.assert_allclose(moving.points[:, :3], still.points[:, :3], atol=1e-4)


def test_moving_sensor_skews_a_static_wall_ahead():
    grid = RayGrid(lidar(azimuth_step_deg=1.0, sweep_sectors=8))
    world = World(static=wall(20.0, width=60.0, height=6.0))
    v = 10.0
    scan = cast_scan(grid, world, origin_pose(), rng(), noise=False, pose_at=lambda dt: sensor_pose(v * dt, 0, 0, 0))
    dt = grid.sector_time[grid.sector[column_of(scan.points, grid)]]
    assert len(np.unique(dt)) >= 3
    # An uncorrected LiDAR reports each point in the frame it had when the point was fired: the wall,
    # 20 m ahead at the frame time, is 20 - v * dt ahead of the sensor at time dt.
    np.testing.assert_allclose(scan.points[:, 0], 20.0 - v * dt, atol=1e-3)


def test_same_seed_same_bytes_different_seed_different_points():
    model = lidar(elevation_blocks=[[5.0, -15.0, 5]], azimuth_step_deg=2.0, range_noise=0.02, dropout=0.05,
                  intensity_noise=0.15, beam_divergence_mrad=3.0)
    grid = RayGrid(model)
    world = World(static=random_scene(3))
    pose = sensor_pose(0.0, 0.0, 0.2, model.mount_height)
    a = cast_scan(grid, world, pose, rng(11))
    b = cast_scan(grid, world, pose, rng(11))
    c = cast_scan(grid, world, pose, rng(12))
    assert a.points.tobytes() == b.points.tobytes()
    np.testing.assert_array_equal(a.owner, b.owner)
    np.testing.assert_array_equal(a.surface, b.surface)
    assert a.points.shape != c.points.shape or a.points.tobytes() != c.points.tobytes()


# --------------------------------------------------------------------------------------------------
# 5. LidarModel
# --------------------------------------------------------------------------------------------------

def test_beam_azimuth_offsets_repeat_the_pattern():
    model = lidar(elevation_blocks=[[5.0, -15.0, 8]], azimuth_offsets_deg=[-1.0, 0.5, 2.0, 3.0])
    np.testing.assert_array_equal(model.beam_azimuth_offsets(), [-1.0, 0.5, 2.0, 3.0] * 2)
    np.testing.assert_array_equal(lidar(elevation_blocks=[[5.0, -15.0, 8]]).beam_azimuth_offsets(), np.zeros(8))
    # The rays carry the offsets: beam e, column 0 points at offset[e].
    az = np.degrees(np.arctan2(RayGrid(model).directions[:, 0, 1], RayGrid(model).directions[:, 0, 0]))
    np.testing.assert_allclose(az, [-1.0, 0.5, 2.0, 3.0] * 2, atol=1e-9)


def test_a_pattern_that_does_not_divide_the_beams_is_refused():
    with pytest.raises(ValueError, match="divide"):
        lidar(elevation_blocks=[[5.0, -15.0, 8]], azimuth_offsets_deg=[1.0, 2.0, 3.0])


def test_shipped_lidars_load():
    models = {name: LidarModel.load(name) for name in ("vlp16", "hdl32", "hdl64")}
    assert models["vlp16"].n_beams == 16 and models["hdl32"].n_beams == 32 and models["hdl64"].n_beams == 64
    assert len(models["hdl64"].azimuth_offsets_deg) == 4
    assert len(models["hdl64"].beam_azimuth_offsets()) == 64
    np.testing.assert_array_equal(models["hdl64"].beam_azimuth_offsets()[:8],
                                  np.tile(models["hdl64"].azimuth_offsets_deg, 2))
    for name, m in models.items():
        assert m.name == name
        assert LidarModel.load(LIDAR_DIR / f"{name}.yaml").to_dict() == m.to_dict()
        assert np.all(np.diff(m.elevations_deg) > 0)
    np.testing.assert_allclose(models["vlp16"].elevations_deg, np.arange(-15.0, 16.0, 2.0))
