"""Procedural vehicle meshes: extent, outward normals (checked by ray casting with Embree), what a
ray meets where a real car has wheels, windows and a roof, determinism."""
import numpy as np
import pytest
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from coff.sim.actors import VEHICLE_SIZES
from coff.sim.materials import PAINTS, material_code
from coff.sim.vehicles import BODY_TYPES, KIND_BODIES, sample_body, vehicle_mesh

GLASS, TYRE, RIM = material_code("glass"), material_code("tyre"), material_code("rim")
PLATE, LAMP, PLASTIC = material_code("plate"), material_code("lamp"), material_code("plastic")
INTERIOR = material_code("interior")
KIND_OF = {body: kind for kind, bodies in KIND_BODIES.items() for body in bodies}
CASES = [(body, seed) for body in BODY_TYPES for seed in range(4)]


def _case(body, seed):
    """A vehicle with a size drawn from its kind's range (seed 0 and 1 take the range's ends)."""
    rng = np.random.default_rng(seed)
    ranges = VEHICLE_SIZES[KIND_OF[body]]
    if seed < 2:
        l, w, h = (r[seed] for r in ranges)
    else:
        l, w, h = (rng.uniform(*r) for r in ranges)
    paint = material_code(PAINTS[seed % 3])
    return vehicle_mesh(body, l, w, h, rng, paint), (l, w, h), paint


def _cast(mesh, origins, dirs):
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, mesh.triangles().astype(np.float32))
    origins = np.ascontiguousarray(np.atleast_2d(origins), dtype=np.float32)
    dirs = np.ascontiguousarray(np.broadcast_to(dirs, origins.shape), dtype=np.float32)
    res = scene.run(origins, dirs, output=1)
    return res["geomID"] != -1, res["primID"], res["tfar"]


def test_kind_bodies_and_sample_body():
    assert set(sum(KIND_BODIES.values(), ())) == set(BODY_TYPES)
    rng = np.random.default_rng(0)
    drawn = {sample_body("car", rng) for _ in range(200)}
    assert drawn == set(KIND_BODIES["car"])
    assert sample_body("truck", rng) == "truck" and sample_body("van", rng) == "van"
    with pytest.raises(ValueError):
        sample_body("bus", rng)
    with pytest.raises(ValueError):
        vehicle_mesh("limousine", 4.5, 1.8, 1.5, rng, material_code("paint_grey"))


@pytest.mark.parametrize("body,seed", CASES)
def test_mesh_fills_the_nominal_box_and_only_mirrors_stick_out(body, seed):
    mesh, (l, w, h), paint = _case(body, seed)
    assert mesh.n_faces <= 900
    assert (mesh.owner == 0).all()
    assert {GLASS, TYRE, RIM, PLATE, LAMP, INTERIOR, paint} <= set(mesh.material.tolist())
    tri = mesh.triangles()
    outside = (np.abs(tri[..., 1]) > w / 2 + 0.01).any(1)
    assert 0 < outside.sum() <= 24 and (mesh.material[outside] == PLASTIC).all()  # two mirror boxes
    assert np.abs(tri[outside][..., 1]).max() <= w / 2 + 0.25
    rest = tri[~outside].reshape(-1, 3)
    lo, hi = rest.min(0), rest.max(0)
    tol = 0.01
    assert lo[0] >= -l / 2 - tol and hi[0] <= l / 2 + tol
    assert lo[1] >= -w / 2 - tol and hi[1] <= w / 2 + tol
    assert lo[2] >= -tol and hi[2] <= h + tol
    np.testing.assert_array_less([0.95 * l, 0.95 * w, 0.95 * h], hi - lo)
    assert abs(tri[mesh.material == TYRE][..., 2].min()) < 1e-6  # wheels stand on the ground


@pytest.mark.parametrize("body,seed", CASES[::2])
def test_normals_face_the_rays_that_hit_them(body, seed):
    mesh, (l, w, h), _ = _case(body, seed)
    rng = np.random.default_rng(100 + seed)
    n = 4000
    azimuth, elevation = rng.uniform(0, 2 * np.pi, n), rng.uniform(-0.1, 1.2, n)
    away = np.column_stack([np.cos(azimuth) * np.cos(elevation), np.sin(azimuth) * np.cos(elevation),
                            np.sin(elevation)])
    targets = rng.uniform([-l / 2, -w / 2, 0], [l / 2, w / 2, h], (n, 3))
    origins = targets + 3 * l * away
    dirs = -away
    hit, prim, _ = _cast(mesh, origins, dirs)
    assert hit.mean() > 0.6
    dots = np.einsum("ij,ij->i", mesh.normals()[prim[hit]], dirs[hit])
    assert (dots < 0).mean() >= 0.95


@pytest.mark.parametrize("body,seed", CASES)
def test_side_rays_meet_wheel_and_window_and_a_top_ray_meets_the_roof(body, seed):
    mesh, (l, w, h), paint = _case(body, seed)
    tri = mesh.triangles()
    # the front-left wheel, found from its tyre's vertices
    tyre = tri[(mesh.material == TYRE) & (tri[..., 1].mean(1) > 0)].reshape(-1, 3)
    radius = tyre[:, 2].max() / 2
    front = tyre[tyre[:, 0] > tyre[:, 0].max() - 2.2 * radius]
    centre_x = (front[:, 0].min() + front[:, 0].max()) / 2
    hit, prim, _ = _cast(mesh, [centre_x, 10.0, radius], [0.0, -1.0, 0.0])
    assert hit[0] and mesh.material[prim[0]] in (TYRE, RIM)
    # a horizontal ray through the middle of the side glass meets glass, then the interior
    normals = mesh.normals()
    side_glass = tri[(mesh.material == GLASS) & (normals[:, 1] > 0.5)].reshape(-1, 3)
    z_mid = (side_glass[:, 2].min() + side_glass[:, 2].max()) / 2
    x_mid = side_glass[:, 0].mean()
    hit, prim, tfar = _cast(mesh, [x_mid, 10.0, z_mid], [0.0, -1.0, 0.0])
    assert hit[0] and mesh.material[prim[0]] == GLASS
    seen = []
    y = 10.0 - tfar[0]
    for _ in range(3):  # go on through the glass, as most rays do
        hit, prim, tfar = _cast(mesh, [x_mid, y - 1e-3, z_mid], [0.0, -1.0, 0.0])
        if not hit[0]:
            break
        seen.append(mesh.material[prim[0]])
        y -= 1e-3 + tfar[0]
        if seen[-1] != GLASS:
            break
    assert INTERIOR in seen
    # straight down at the centre: the roof (or a truck's cargo box), near the full height
    hit, prim, tfar = _cast(mesh, [0.0, 0.0, h + 5.0], [0.0, 0.0, -1.0])
    assert hit[0] and mesh.material[prim[0]] == paint
    assert h + 5.0 - tfar[0] == pytest.approx(h, abs=0.05)


@pytest.mark.parametrize("body", BODY_TYPES)
def test_wheel_count(body):
    mesh, _, _ = _case(body, 2)
    tyres = mesh.triangles()[mesh.material == TYRE]
    lo, hi = tyres[..., 0].min(1), tyres[..., 0].max(1)
    order = np.argsort(lo)
    # x-intervals of the triangles overlap within a tyre and leave a gap between axles
    reach = np.maximum.accumulate(hi[order])
    axles = 1 + int((lo[order][1:] > reach[:-1] + 0.05).sum())
    assert axles == (3 if body == "truck" else 2)


@pytest.mark.parametrize("body", BODY_TYPES)
def test_same_seed_same_mesh_other_seed_other_shape(body):
    args = (body, *(np.mean(r) for r in VEHICLE_SIZES[KIND_OF[body]]))
    paint = material_code("paint_white")
    a = vehicle_mesh(*args, np.random.default_rng(7), paint)
    b = vehicle_mesh(*args, np.random.default_rng(7), paint)
    c = vehicle_mesh(*args, np.random.default_rng(8), paint)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.material, b.material)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_uses_only_the_callers_rng():
    np.random.seed(0)
    before = np.random.get_state()[1].copy()
    vehicle_mesh("sedan", 4.5, 1.8, 1.45, np.random.default_rng(1), material_code("paint_grey"))
    assert np.array_equal(np.random.get_state()[1], before)
