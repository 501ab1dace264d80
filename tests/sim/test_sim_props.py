"""Roadside clutter: see-through foliage (checked by ray casting with Embree), sizes, owners, budgets."""
import numpy as np
import pytest
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from coff.sim import props
from coff.sim.materials import material_code
from coff.sim.mesh import PERSON, STATIC, Mesh

SEEDS = range(5)
FOLIAGE, BARK = material_code("foliage"), material_code("bark")


def cast(mesh: Mesh, origins: np.ndarray, directions: np.ndarray) -> dict:
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, mesh.triangles().astype(np.float32))
    return scene.run(origins.astype(np.float32), directions.astype(np.float32), output=1)


def canopy_bundle(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal +x rays on a grid over the central half of the canopy's silhouette, from far -x."""
    leaves = mesh.vertices[mesh.faces[mesh.material == FOLIAGE]].reshape(-1, 3)
    lo, hi = leaves.min(0), leaves.max(0)
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    g = np.linspace(-0.5, 0.5, 21)
    yy, zz = np.meshgrid(centre[1] + g * half[1], centre[2] + g * half[2])
    origins = np.column_stack([np.full(yy.size, lo[0] - 10.0), yy.ravel(), zz.ravel()])
    return origins, np.tile([1.0, 0.0, 0.0], (len(origins), 1))


def assert_partly_transparent(hits: dict):
    missed = hits["geomID"] < 0
    assert 0.10 <= missed.mean() <= 0.80, f"{missed.mean():.2f} of the rays pass through"
    depth = hits["tfar"][~missed]
    spread = np.percentile(depth, 95) - np.percentile(depth, 5)
    assert spread > 0.5, f"hits within {spread:.2f} m: a shell, not foliage"


@pytest.mark.parametrize("seed", SEEDS)
def test_canopy_lets_some_rays_through_and_scatters_the_rest_in_depth(seed):
    tree = props.tree(np.random.default_rng(seed), 0.0, 0.0, 0.0)
    assert_partly_transparent(cast(tree, *canopy_bundle(tree)))


@pytest.mark.parametrize("seed", SEEDS)
def test_hedge_is_partly_transparent_across(seed):
    hedge = props.hedge(np.random.default_rng(seed), (0.0, 0.0), (5.0, 0.0), 1.2, 1.0, 0.0)
    x, z = np.meshgrid(np.linspace(0.5, 4.5, 41), np.linspace(0.3, 0.9, 7))
    origins = np.column_stack([x.ravel(), np.full(x.size, -10.0), z.ravel()])
    assert_partly_transparent(cast(hedge, origins, np.tile([0.0, 1.0, 0.0], (len(origins), 1))))


def test_hedge_follows_its_segment_and_stays_in_budget():
    p0, p1 = np.array([3.0, 1.0]), np.array([3.0 + 8 * np.cos(0.7), 1.0 + 8 * np.sin(0.7)])
    hedge = props.hedge(np.random.default_rng(0), p0, p1, 1.5, 0.8, 2.0)
    assert hedge.n_faces <= 60 * 8
    # every vertex near the segment (within half the depth plus a leaf) and under the height
    d = (p1 - p0) / 8
    rel = hedge.vertices[:, :2] - p0
    along, across = rel @ d, rel @ [-d[1], d[0]]
    assert along.min() > -0.4 and along.max() < 8.4
    assert np.abs(across).max() < 0.4 + 0.4
    assert hedge.vertices[:, 2].max() < 2.0 + 1.5 + 0.4
    assert np.all(hedge.material == FOLIAGE)


@pytest.mark.parametrize("scale", [0.6, 1.0, 1.6])
@pytest.mark.parametrize("seed", SEEDS)
def test_tree_canopy_clears_parked_cars_and_fits_its_budget(seed, scale):
    z = 1.3
    tree = props.tree(np.random.default_rng(seed), 4.0, -2.0, z, scale)
    leaves = tree.vertices[tree.faces[tree.material == FOLIAGE]]
    assert leaves[..., 2].min() >= z + 2.4
    assert tree.n_faces <= 1500
    assert (tree.material == FOLIAGE).sum() >= 250 * scale ** 2  # many small clumps, not a few big ones
    assert set(np.unique(tree.material)) == {FOLIAGE, BARK}


@pytest.mark.parametrize("seed", SEEDS)
def test_low_ray_hits_the_trunk(seed):
    tree = props.tree(np.random.default_rng(seed), 4.0, -2.0, 0.5)
    hits = cast(tree, np.array([[-10.0, -2.0, 1.5]]), np.array([[1.0, 0.0, 0.0]]))
    assert hits["geomID"][0] >= 0
    assert tree.material[hits["primID"][0]] == BARK
    assert 13.5 < hits["tfar"][0] < 14.0  # trunk radius at most 0.2 m at scale 1


def test_leaf_clumps_fill_the_ellipsoids_with_a_dense_core():
    mesh = props.leaf_clumps(np.random.default_rng(0), [[0.0, 0.0, 5.0]], [[2.0, 2.0, 1.0]], 4000, (0.2, 0.5))
    assert mesh.n_faces == 4000
    centres = mesh.triangles().mean(axis=1)
    r = np.linalg.norm((centres - [0.0, 0.0, 5.0]) / [2.0, 2.0, 1.0], axis=1)
    assert r.max() < 1.2
    # per unit volume the inner half of the radius holds more than the outer shell
    inner = (r < 0.5).sum() / 0.5 ** 3
    outer = (r >= 0.5).sum() / (1 - 0.5 ** 3)
    assert inner > 1.5 * outer
    edges = np.linalg.norm(mesh.triangles() - np.roll(mesh.triangles(), 1, axis=1), axis=2)
    assert 0.1 < edges.min() and edges.max() < 0.8
    normals = mesh.normals()
    assert np.abs(normals.mean(0)).max() < 0.05  # random orientation


@pytest.mark.parametrize("seed", SEEDS)
def test_pedestrian_height_owner_and_budget(seed):
    person = props.pedestrian(np.random.default_rng(seed), 1.0, 2.0, 0.3, 0.5)
    lo, hi = person.bounds()
    assert 1.5 <= hi[2] - lo[2] <= 1.95
    assert np.all(person.owner == PERSON)
    assert person.n_faces <= 300
    assert set(np.unique(person.material)) <= {material_code("clothing"), material_code("skin")}


@pytest.mark.parametrize("seed", SEEDS)
def test_bicycle_size_wheels_and_owner(seed):
    yaw = 0.9
    bike = props.bicycle(np.random.default_rng(seed), 5.0, -1.0, 0.2, yaw)
    local = bike.transformed(0.0, (-5.0, 1.0, -0.2)).transformed(-yaw)
    lo, hi = local.bounds()
    assert 1.6 <= hi[0] - lo[0] <= 1.9
    assert hi[1] - lo[1] < 0.7  # the handlebar is the widest part
    assert np.all(bike.owner == STATIC)
    assert bike.n_faces <= 300
    tyre = local.vertices[local.faces[local.material == material_code("tyre")]].reshape(-1, 3)
    assert 0.66 <= tyre[:, 2].max() - tyre[:, 2].min() <= 0.72  # wheel diameter 2 x 0.33-0.35 m
    # a ray through a wheel beside its hub meets no spokes
    hub_x, hub_z = tyre[:, 0].min() + 0.34, 0.34
    hits = cast(local, np.array([[hub_x + 0.15, -5.0, hub_z - 0.1]]), np.array([[0.0, 1.0, 0.0]]))
    assert hits["geomID"][0] < 0


@pytest.mark.parametrize("seed", SEEDS)
def test_cyclist_is_a_person_on_a_bicycle(seed):
    rider = props.cyclist(np.random.default_rng(seed), 0.0, 0.0, 0.0, 0.0)
    assert np.all(rider.owner == PERSON)
    assert rider.n_faces <= 500
    lo, hi = rider.bounds()
    assert 1.6 <= hi[0] - lo[0] <= 1.9
    assert 1.4 <= hi[2] - lo[2] <= 2.0
    assert {material_code("tyre"), material_code("clothing"), material_code("skin")} <= set(rider.material)


BUDGETS = {"pedestrian": 300, "cyclist": 500, "bicycle": 300, "lamp_post": 150, "sign": 100,
           "traffic_light": 150, "bollard": 100, "bin": 100, "bush": 200}


def every_item(seed: int, x: float, y: float, z: float) -> dict[str, Mesh]:
    rng = np.random.default_rng(seed)
    return {
        "tree": props.tree(rng, x, y, z),
        "hedge": props.hedge(rng, (x, y), (x + 3.0, y + 1.0), 1.2, 0.8, z),
        "bush": props.bush(rng, x, y, z, 0.8),
        "lamp_post": props.lamp_post(rng, x, y, z, 6.0),
        "sign": props.sign(rng, x, y, z, 1.0),
        "traffic_light": props.traffic_light(rng, x, y, z, 2.0),
        "bollard": props.bollard(rng, x, y, z),
        "bin": props.bin(rng, x, y, z),
        "pedestrian": props.pedestrian(rng, x, y, z, 0.3),
        "cyclist": props.cyclist(rng, x, y, z, -0.4),
        "bicycle": props.bicycle(rng, x, y, z, 2.5),
    }


@pytest.mark.parametrize("seed", SEEDS)
def test_every_item_stands_on_the_ground_near_its_position_within_budget(seed):
    x, y, z = 10.0, -4.0, 1.7
    for name, mesh in every_item(seed, x, y, z).items():
        assert mesh.n_faces > 0, name
        assert abs(mesh.vertices[:, 2].min() - z) < 0.02, name
        assert mesh.n_faces <= BUDGETS.get(name, 1500), (name, mesh.n_faces)
        # the item's footprint contains (or touches) its position
        lo, hi = mesh.bounds()
        assert lo[0] - 0.3 <= x <= hi[0] + 0.3 and lo[1] - 0.3 <= y <= hi[1] + 0.3, name
        assert np.all(np.isfinite(mesh.vertices)), name


def test_street_furniture_materials_and_sizes():
    rng = np.random.default_rng(3)
    lamp = props.lamp_post(rng, 0.0, 0.0, 0.0, 7.0)
    assert 7.0 <= lamp.bounds()[1][2] <= 7.6
    assert {material_code("pole"), material_code("metal"), material_code("lamp")} <= set(lamp.material)
    shapes = set()
    for seed in range(20):
        plate = props.sign(np.random.default_rng(seed), 0.0, 0.0, 0.0, 0.0)
        front = plate.material == material_code("sign")
        shapes.add(int(front.sum()))
        assert plate.normals()[front][:, 0].min() > 0.99  # the retro-reflective side faces yaw
    assert shapes == {3, 4, 12}  # triangle, square, round (fans of 3, 4, 12 triangles)
    light = props.traffic_light(rng, 0.0, 0.0, 0.0, 0.0)
    assert (light.material == material_code("lamp")).sum() >= 3 * 8
    assert 0.7 <= props.bollard(rng, 0.0, 0.0, 0.0).bounds()[1][2] <= 1.1
    assert 0.6 <= props.bin(rng, 0.0, 0.0, 0.0).bounds()[1][2] <= 1.2


def test_same_seed_same_items_and_different_seeds_different_trees():
    a, b = every_item(7, 0.0, 0.0, 0.0), every_item(7, 0.0, 0.0, 0.0)
    for name in a:
        for field in ("vertices", "faces", "material", "owner"):
            assert np.array_equal(getattr(a[name], field), getattr(b[name], field)), (name, field)
    t1 = props.tree(np.random.default_rng(1), 0.0, 0.0, 0.0)
    t2 = props.tree(np.random.default_rng(2), 0.0, 0.0, 0.0)
    assert t1.n_faces != t2.n_faces or not np.allclose(t1.vertices, t2.vertices)


def test_randomness_comes_only_from_the_generator():
    np.random.seed(0)
    first = props.tree(np.random.default_rng(5), 0.0, 0.0, 0.0)
    np.random.seed(1)
    second = props.tree(np.random.default_rng(5), 0.0, 0.0, 0.0)
    assert np.array_equal(first.vertices, second.vertices)
