"""Buildings and structures: recessed windows, inner core, footprint, normals, fences, determinism."""
import numpy as np
import pytest
from embreex import rtcore_scene as rtcs
from embreex.mesh_construction import TriangleMesh

from coff.sim.buildings import facade_building, fence, guard_rail, railing, wall
from coff.sim.materials import material_code
from coff.sim.mesh import STATIC

WINDOW, FACADE, CONCRETE = material_code("window"), material_code("facade"), material_code("concrete")
METAL, WIRE = material_code("metal"), material_code("wire_mesh")


def cast(mesh, origins, dirs):
    scene = rtcs.EmbreeScene()
    TriangleMesh(scene, mesh.triangles().astype(np.float32))
    return scene.run(np.asarray(origins, np.float32), np.asarray(dirs, np.float32), output=1)


def facade_rays(rng, n=4000):
    """Rays from y = -20 straight at the south façade (y = 0) of a 30 x 20 x 15 block."""
    o = np.column_stack([rng.uniform(1.5, 28.5, n), np.full(n, -20.0), rng.uniform(5.0, 14.0, n)])
    return o, np.tile([0.0, 1.0, 0.0], (n, 1))


def test_windows_recessed_and_core_behind():
    m = facade_building(np.random.default_rng(3), 0, 0, 30, 20, 15, style="plain")
    assert m.n_faces <= 4000 and np.all(m.owner == STATIC)
    o, d = facade_rays(np.random.default_rng(0))
    res = cast(m, o, d)
    assert np.all(res["geomID"] >= 0)
    depth = o[:, 1] + res["tfar"]
    mat = m.material[res["primID"]]
    on_facade = (mat == FACADE) & (np.abs(depth) < 1e-3)
    on_pane = mat == WINDOW
    assert 0.6 < on_facade.mean() + on_pane.mean() <= 1.0  # the rest: jambs seen edge-on
    assert 0.1 < on_pane.mean() < 0.6
    assert np.all((depth[on_pane] >= 0.15 - 1e-3) & (depth[on_pane] <= 0.4 + 1e-3))
    assert np.ptp(depth[on_pane]) < 1e-3  # one recess depth on a façade row
    # carry on through the glass: the inner core, 2-4 m behind the pane
    # (away from the corners, where a ray may pass beside the core to the far side's glass)
    mid = on_pane & (o[:, 0] > 5.0) & (o[:, 0] < 25.0)
    o2 = o[mid] + (res["tfar"][mid] + 1e-3)[:, None] * d[mid]
    res2 = cast(m, o2, d[mid])
    assert np.all(res2["geomID"] >= 0)
    assert np.all(m.material[res2["primID"]] == CONCRETE)
    gap = res2["tfar"]
    assert np.all((gap > 2.0 - 1e-3) & (gap < 4.0 + 1e-3))


def test_ground_floor_shops_and_doors():
    hits = []
    for seed in range(4):
        m = facade_building(np.random.default_rng(seed), 0, 0, 30, 20, 15, style="plain")
        rng = np.random.default_rng(1)
        o = np.column_stack([rng.uniform(1, 29, 3000), np.full(3000, -20.0), rng.uniform(0.1, 3.0, 3000)])
        res = cast(m, o, np.tile([0.0, 1.0, 0.0], (3000, 1)))
        hits.append((m.material[res["primID"]] == WINDOW).mean())
    assert np.mean(hits) > 0.3  # shop windows are large


@pytest.mark.parametrize("style", ["plain", "pilasters", "balconies"])
def test_footprint_and_outward_normals(style):
    x0, y0, x1, y1, h = 10.0, -5.0, 40.0, 15.0, 15.0
    m = facade_building(np.random.default_rng(7), x0, y0, x1, y1, h, base_z=0.3, style=style)
    lo, hi = m.bounds()
    assert np.all(lo >= [x0 - 1e-9, y0 - 1e-9, 0.3 - 1e-9]) and np.all(hi <= [x1 + 1e-9, y1 + 1e-9, 0.3 + h + 1e-9])
    assert m.n_faces <= 4000
    rng = np.random.default_rng(2)
    n = 4000
    # rays from all around, aimed at random points on the block, slightly downward
    ang = rng.uniform(0, 2 * np.pi, n)
    target = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n), rng.uniform(0.5, 15, n)])
    origin = target + 60 * np.column_stack([np.cos(ang), np.sin(ang), np.full(n, 0.2)])
    dirs = target - origin
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    res = cast(m, origin, dirs)
    hit = res["geomID"] >= 0
    assert hit.mean() > 0.9
    dots = np.einsum("ij,ij->i", m.normals()[res["primID"][hit]], dirs[hit])
    assert (dots < 0).mean() >= 0.95


def test_determinism():
    a = facade_building(np.random.default_rng(11), 0, 0, 25, 18, 12)
    b = facade_building(np.random.default_rng(11), 0, 0, 25, 18, 12)
    c = facade_building(np.random.default_rng(12), 0, 0, 25, 18, 12)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.material, b.material)
    assert a.n_faces != c.n_faces or not np.allclose(a.vertices, c.vertices)
    f1, f2 = fence(np.random.default_rng(5), (0, 0), (20, 3), 2.0), fence(np.random.default_rng(5), (0, 0), (20, 3), 2.0)
    assert np.array_equal(f1.vertices, f2.vertices)


def test_wall():
    m = wall((0, 0), (10, 0), 2.0, thickness=0.3, base_z=0.5)
    lo, hi = m.bounds()
    np.testing.assert_allclose(lo, [0, -0.15, 0.5], atol=1e-12)
    np.testing.assert_allclose(hi, [10, 0.15, 2.5], atol=1e-12)
    assert np.all(m.material == CONCRETE)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_fence_wire_and_posts(side):
    m = fence(np.random.default_rng(0), (0, 0), (12, 0), 2.0, base_z=0.2)
    rng = np.random.default_rng(1)
    n = 2000
    o = np.column_stack([rng.uniform(0.2, 11.8, n), np.full(n, 5.0 * side), rng.uniform(0.4, 1.9, n)])
    d = np.tile([0.0, -side, 0.0], (n, 1))
    res = cast(m, o, d)
    mat = m.material[res["primID"]]
    assert (res["geomID"] >= 0).all()
    assert (mat == WIRE).mean() > 0.9
    dots = np.einsum("ij,ij->i", m.normals()[res["primID"]], d)
    assert (dots < 0).mean() >= 0.95
    # posts: metal, spaced 2-3 m, at both ends
    post_x = np.array([0.0, 12.0])
    res = cast(m, np.column_stack([post_x, np.full(2, 5.0 * side), np.full(2, 1.2)]), np.tile([0.0, -side, 0.0], (2, 1)))
    assert np.all(m.material[res["primID"]] == METAL)
    assert np.all(m.material[m.material != WIRE] == METAL)


def test_railing_and_guard_rail():
    r = railing(np.random.default_rng(0), (0, 0), (10, 0), height=1.0)
    lo, hi = r.bounds()
    assert hi[2] == pytest.approx(1.0) and hi[1] - lo[1] <= 0.06 + 1e-9 and np.all(r.material == METAL)
    g = guard_rail((0, 0), (20, 0), base_z=1.0)
    res = cast(g, [[5.0, 5.0, 1.7], [5.0, 5.0, 1.3], [5.0, 5.0, 2.0]], np.tile([0.0, -1.0, 0.0], (3, 1)))
    assert list(res["geomID"] >= 0) == [True, False, False]  # beam between 0.55 and 0.85 m up
    assert np.dot(g.normals()[res["primID"][0]], [0, -1, 0]) < 0
    posts = g.triangles().mean(1)
    assert np.all(g.material == METAL) and len(np.unique(np.round(posts[posts[:, 2] < 1.5][:, 0]))) >= 11
