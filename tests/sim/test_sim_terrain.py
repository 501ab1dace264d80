"""Terrain: known heights, the mesh against height(), kerbs, materials, paint, size."""
import numpy as np
import pytest
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from coff.sim.materials import material_code
from coff.sim.mesh import GROUND
from coff.sim.terrain import KERB_FACE, Road, Terrain

HW, CAMBER, KERB, WALK, GRADE, VERGE = 10.5, 0.02, 0.15, 3.0, 0.02, -0.05


def cast(mesh, origins, dirs):
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, mesh.triangles().astype(np.float32))
    return scene.run(np.asarray(origins, np.float32), np.asarray(dirs, np.float32), output=1)


def multilane(**kw):
    road = Road((0.0, 0.0), "x", 320.0, HW, lane_marks=(3.5, 7.0, -3.5, -7.0), solid_marks=(0.0,), camber=CAMBER)
    return Terrain([road], kerb_height=KERB, walkway_width=WALK, grade=GRADE, verge_slope=VERGE, **kw)


def crossroads():
    roads = [Road((0.0, 0.0), "x", 300.0, 7.0, (3.5, -3.5), (0.0,)), Road((0.0, 0.0), "y", 300.0, 7.0, (3.5, -3.5), (0.0,))]
    return Terrain(roads, kerb_height=0.12, walkway_width=3.0, grade=GRADE, verge_slope=0.03)


def test_known_heights():
    t = multilane()
    assert t.height(0.0, 0.0) == pytest.approx(0.0)  # the crown
    assert t.height(50.0, 0.0) == pytest.approx(GRADE * 50)  # grade along x
    assert t.height(-20.0, HW) == pytest.approx(-20 * GRADE - CAMBER * HW)  # camber fall at the edge
    assert t.height(-20.0, -HW / 2) == pytest.approx(-20 * GRADE - CAMBER * HW / 2)
    assert t.height(10.0, HW + 0.02) == pytest.approx(10 * GRADE - CAMBER * HW + KERB)  # kerb step
    assert t.height(10.0, -(HW + WALK)) == pytest.approx(10 * GRADE - CAMBER * HW + KERB)  # walkway end
    assert t.height(10.0, HW + WALK + 4.0) == pytest.approx(10 * GRADE - CAMBER * HW + KERB + VERGE * 4.0)
    z = t.height(np.array([[0.0, 1.0]]), np.array([[0.0], [1.0]]))  # vectorised, broadcast
    assert z.shape == (2, 2)
    np.testing.assert_allclose(t.surface(np.array([0.0, 0.0, 0.0]), np.array([0.0, HW + 1, HW + WALK + 1])), [0, 1, 2])


def test_junction_has_no_step():
    t = crossroads()
    # along the x-road's centreline through the junction the height is continuous
    x = np.linspace(-20, 20, 4001)
    z = t.height(x, np.full_like(x, 0.0))
    assert np.abs(np.diff(z)).max() < 1e-3
    # and on a line crossing the junction off-centre (cuts both roads' cambers)
    z = t.height(x, np.full_like(x, 3.0))
    assert np.abs(np.diff(z)).max() < 1e-3
    # inside the junction: the max over both roads
    assert t.height(2.0, 5.0) == pytest.approx(2.0 * GRADE - 0.02 * 2.0)
    # walkway corner of the junction is raised by the kerb
    assert t.height(8.0, 8.0) == pytest.approx(8.0 * GRADE - 0.02 * 7.0 + 0.12)


def test_flat():
    t = Terrain.flat()
    assert np.all(t.height(np.array([-100.0, 3.0]), np.array([5.0, 70.0])) == 0)
    m = t.mesh((-10, 10), (-5, 5), cell=5.0)
    assert np.allclose(m.vertices[:, 2], 0) and np.all(m.material == material_code("asphalt"))


def away_from_lines(rng, n, xr, yr, lines_x, lines_y, gap=0.02):
    x, y = rng.uniform(*xr, 4 * n), rng.uniform(*yr, 4 * n)
    ok = (np.abs(x[:, None] - lines_x[None]).min(1) > gap) & (np.abs(y[:, None] - lines_y[None]).min(1) > gap)
    return x[ok][:n], y[ok][:n]


@pytest.mark.parametrize("make", [multilane, crossroads, lambda: multilane(lot=True)])
def test_mesh_matches_height(make):
    t = make()
    xr, yr = (-160.0, 160.0), (-70.0, 70.0)
    ground = t.mesh(xr, yr, paint=False)
    assert np.all(ground.owner == GROUND)
    assert np.all(ground.normals()[:, 2] > 0)  # every triangle faces up
    rng = np.random.default_rng(0)
    lx, ly = np.unique(ground.vertices[:, 0]), np.unique(ground.vertices[:, 1])
    x, y = away_from_lines(rng, 20000, (-159, 159), (-69, 69), lx, ly)
    res = cast(ground, np.column_stack([x, y, np.full_like(x, 50.0)]), np.tile([0.0, 0.0, -1.0], (len(x), 1)))
    assert np.all(res["geomID"] >= 0)
    np.testing.assert_allclose(50.0 - res["tfar"], t.height(x, y), atol=1e-3)


def test_kerb_face_hit_by_low_ray():
    t = multilane()
    m = t.mesh((-20, 20), (-20, 20))
    x = np.linspace(-15, 15, 31)
    y0 = np.full_like(x, HW - 0.5)
    z0 = t.height(x, np.full_like(x, HW)) + 0.05  # 5 cm above the road at its edge
    res = cast(m, np.column_stack([x, y0, z0]), np.tile([0.0, 1.0, 0.0], (len(x), 1)))
    assert np.all(res["geomID"] >= 0)
    y_hit = y0 + res["tfar"]
    assert np.all(np.abs(y_hit - HW) < 0.02)
    # the face is near-vertical and concrete
    n = m.normals()[res["primID"]]
    assert np.all(n[:, 1] < -0.9)
    assert np.all(m.material[res["primID"]] == material_code("concrete"))


def test_materials_and_paint():
    t = multilane()
    m = t.mesh((-40, 40), (-20, 20))
    pts = np.array([[1.0, 5.2], [1.0, HW + 1.5], [1.0, HW + WALK + 2.0], [3.0, 3.5], [1.5, 0.0], [0.0, 3.5]])
    res = cast(m, np.column_stack([pts[:, :2], np.full(len(pts), 30.0)]), np.tile([0.0, 0.0, -1.0], (len(pts), 1)))
    names = ["asphalt", "concrete", "grass", "lane_paint", "lane_paint", "asphalt"]  # dashes on [2, 5], gap at x = 0
    assert [int(c) for c in m.material[res["primID"]]] == [material_code(n) for n in names]
    z = 30.0 - res["tfar"]
    assert z[3] - t.height(3.0, 3.5) == pytest.approx(0.005, abs=2e-4)  # paint 5 mm up, on the camber
    paint = m.material == material_code("lane_paint")
    tri = m.triangles()[paint]
    width = tri[..., 1].max(1) - tri[..., 1].min(1)
    assert np.all(width <= 0.15 + 1e-9)
    # dashes: 3 m on, 6 m off along the lane line at y = 3.5
    dash = tri[np.abs(tri[..., 1].mean(1) - 3.5) < 0.1]
    x0, x1 = dash[..., 0].min(1), dash[..., 0].max(1)
    inner = (x0 > -40 + 1e-6) & (x1 < 40 - 1e-6)
    np.testing.assert_allclose(x1[inner] - x0[inner], 3.0)
    np.testing.assert_allclose(np.diff(np.unique(np.round(x0[inner], 6))), 9.0)


def test_paint_stops_at_the_junction():
    t = crossroads()
    paint = t.paint_mesh()
    centre = paint.triangles().mean(1)
    inside = (np.abs(centre[:, 0]) < 7.0) & (np.abs(centre[:, 1]) < 7.0)
    assert paint.n_faces > 0 and not inside.any()


def test_triangle_budget():
    for t in (multilane(), crossroads()):
        m = t.mesh((-160, 160), (-70, 70), cell=1.0)
        assert m.n_faces < 250_000
