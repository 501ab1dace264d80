"""Building and structure meshes: façades with recessed windows, walls, fences, railings, guard rails.

Everything is in world coordinates, owner ``STATIC`` unless told, with all randomness drawn from the
``rng`` argument.  Triangles are wound so their normals point out (towards where a ray comes from);
thin see-through panels (wire mesh) are two sheets 2 mm apart, one facing each side.
"""
from __future__ import annotations

import numpy as np

from coff.sim.materials import material_code
from coff.sim.mesh import STATIC, Mesh, box, cylinder

Z = np.array([0.0, 0.0, 1.0])


def _rect(p, a, b, material: int, owner: int) -> Mesh:
    """The parallelogram p, p + a, p + a + b, p + b; its normal is a x b."""
    p, a, b = (np.asarray(v, dtype=np.float64) for v in (p, a, b))
    return Mesh(np.array([p, p + a, p + a + b, p + b]), [[0, 1, 2], [0, 2, 3]], material, owner)


def _recess(P, U, N, ua, ub, va, vb, depth, pane: int, jamb: int, owner: int) -> list[Mesh]:
    """A rectangular opening [ua, ub] x [va, vb] sunk ``depth`` into a façade: 4 jambs and a pane."""
    w, h = ub - ua, vb - va
    back = lambda u, v: P(u, v) - depth * N  # noqa: E731
    return [_rect(back(ua, va), w * U, h * Z, pane, owner),  # the pane faces out
            _rect(back(ua, va), h * Z, depth * N, jamb, owner),  # left jamb faces +U
            _rect(back(ub, va), depth * N, h * Z, jamb, owner),  # right jamb faces -U
            _rect(back(ua, va), depth * N, w * U, jamb, owner),  # sill faces up
            _rect(back(ua, vb), w * U, depth * N, jamb, owner)]  # head faces down


def _wall_with_openings(P, U, length, v0, v1, openings, material: int, owner: int) -> list[Mesh]:
    """Façade surface over [0, length] x [v0, v1] with rectangular holes (ua, ub, va, vb), sorted by ua."""
    parts, cursor = [], 0.0
    for ua, ub, va, vb in openings:
        if ua > cursor:
            parts.append(_rect(P(cursor, v0), (ua - cursor) * U, (v1 - v0) * Z, material, owner))
        if va > v0:
            parts.append(_rect(P(ua, v0), (ub - ua) * U, (va - v0) * Z, material, owner))
        if vb < v1:
            parts.append(_rect(P(ua, vb), (ub - ua) * U, (v1 - vb) * Z, material, owner))
        cursor = ub
    if cursor < length:
        parts.append(_rect(P(cursor, v0), (length - cursor) * U, (v1 - v0) * Z, material, owner))
    return parts


def _row(rng, length: float, pitch: tuple[float, float], width: tuple[float, float], margin: float = 0.8):
    """Evenly spaced openings (ua, ub) along a façade of ``length``."""
    n = int((length - 2 * margin) // rng.uniform(*pitch))
    if n <= 0:
        return []
    w = min(rng.uniform(*width), 0.7 * (length - 2 * margin) / n)
    centres = margin + (np.arange(n) + 0.5) * (length - 2 * margin) / n
    return [(c - w / 2, c + w / 2) for c in centres]


def facade_building(rng: np.random.Generator, x0: float, y0: float, x1: float, y1: float, height: float,
                    base_z: float = 0.0, style: str | None = None, owner: int = STATIC) -> Mesh:
    """An axis-aligned block on [x0, x1] x [y0, y1] with storeys, recessed windows and an inner core.

    Every façade has a ground floor (3.5-4.5 m) of shop windows and door recesses, then storeys of
    ~3 m with a row of windows sunk 0.15-0.4 m (jambs + a ``window`` pane).  A solid core 2-4 m
    behind the façades catches rays that pass through the glass.  ``style``: "plain", "pilasters"
    (strips between the windows) or "balconies" (slabs with a metal parapet); None draws one.  The
    façade plane sits inside the footprint by the depth of whatever stands proud of it, so nothing
    leaves the footprint.
    """
    x0, x1 = sorted((float(x0), float(x1)))
    y0, y1 = sorted((float(y0), float(y1)))
    if x1 - x0 < 6 or y1 - y0 < 6 or height < 4:
        raise ValueError("facade_building: need a footprint of at least 6 m x 6 m and a height >= 4 m")
    style = style or str(rng.choice(["plain", "pilasters", "balconies"]))
    if style not in ("plain", "pilasters", "balconies"):
        raise ValueError(f"facade_building: unknown style {style!r}")
    facade, window, concrete, metal = (material_code(m) for m in ("facade", "window", "concrete", "metal"))
    proud = {"plain": 0.0, "pilasters": 0.2, "balconies": 1.2}[style]
    ax0, ay0, ax1, ay1 = x0 + proud, y0 + proud, x1 - proud, y1 - proud
    ground_h = min(rng.uniform(3.5, 4.5), height - 0.5)
    storey = rng.uniform(2.9, 3.3)
    n_storeys = int((height - ground_h - 0.4) // storey)
    recess = rng.uniform(0.15, 0.4)
    core_gap = rng.uniform(2.0, 4.0)
    core_gap = min(core_gap, (min(ax1 - ax0, ay1 - ay0) - 1.0) / 2)
    win_w, win_h, sill, pitch = rng.uniform(1.0, 1.6), rng.uniform(1.3, 1.8), rng.uniform(0.8, 1.0), rng.uniform(2.4, 3.4)
    top = base_z + height
    parts: list[Mesh] = []
    # the four façades, each as (start corner, along U, outward N, length)
    sides = [((ax0, ay0), (1, 0), (0, -1), ax1 - ax0), ((ax1, ay0), (0, 1), (1, 0), ay1 - ay0),
             ((ax1, ay1), (-1, 0), (0, 1), ax1 - ax0), ((ax0, ay1), (0, -1), (-1, 0), ay1 - ay0)]
    for (sx, sy), (ux, uy), (nx, ny), length in sides:
        U, N = np.array([ux, uy, 0.0]), np.array([nx, ny, 0.0])
        origin = np.array([sx, sy, base_z])
        P = lambda u, v, o=origin, U=U: o + u * U + v * Z  # noqa: E731
        # ground floor: bays that are shop windows or doors
        openings, recesses = [], []
        for ua, ub in _row(rng, length, (4.5, 7.0), (3.0, 4.5), margin=1.0):
            if rng.random() < 0.3:  # a door recess in the middle of the bay
                c, w = (ua + ub) / 2, rng.uniform(1.2, 2.0)
                ua, ub, va, vb, d = c - w / 2, c + w / 2, 0.0, min(2.4, ground_h - 0.3), rng.uniform(0.4, 1.0)
                pane = window if rng.random() < 0.6 else metal
            else:
                va, vb, d, pane = 0.4, ground_h - rng.uniform(0.5, 0.9), rng.uniform(0.15, 0.3), window
            openings.append((ua, ub, va, vb))
            recesses += _recess(P, U, N, ua, ub, va, vb, d, pane, facade, owner)
        parts += _wall_with_openings(P, U, length, 0.0, ground_h, openings, facade, owner) + recesses
        # upper storeys
        cols = _row(rng, length, (pitch, pitch + 1e-6), (win_w, win_w + 1e-6))
        for k in range(n_storeys):
            v0 = ground_h + k * storey
            openings = [(ua, ub, v0 + sill, v0 + sill + win_h) for ua, ub in cols]
            parts += _wall_with_openings(P, U, length, v0, v0 + storey, openings, facade, owner)
            for ua, ub, va, vb in openings:
                parts += _recess(P, U, N, ua, ub, va, vb, recess, window, facade, owner)
            if style == "balconies" and k % 2 == 0 and cols:
                for ua, ub in cols[::2]:
                    c = (ua + ub) / 2
                    w = ub - ua + 1.2
                    mid = P(c, v0) + N * proud / 2
                    parts.append(box((w, proud, 0.2), mid + 0.1 * Z, np.arctan2(U[1], U[0]), concrete, owner))
                    parts.append(box((w, 0.05, 1.0), mid + N * (proud / 2 - 0.03) + 0.7 * Z,
                                     np.arctan2(U[1], U[0]), metal, owner))
        parts += _wall_with_openings(P, U, length, ground_h + n_storeys * storey, height, [], facade, owner)
        if style == "pilasters":
            for u in [0.0] + [(a[1] + b[0]) / 2 for a, b in zip(cols[:-1], cols[1:])] + [length]:
                u = min(max(u, 0.2), length - 0.2)
                parts.append(box((0.4, proud, height - ground_h), P(u, (height + ground_h) / 2) + N * proud / 2,
                                 np.arctan2(U[1], U[0]), facade, owner))
    # roof over the façades, and the core the windows look onto
    parts.append(_rect((ax0, ay0, top), (ax1 - ax0, 0, 0), (0, ay1 - ay0, 0), concrete, owner))
    d = recess + core_gap
    parts.append(box((ax1 - ax0 - 2 * d, ay1 - ay0 - 2 * d, height - 0.02),
                     ((ax0 + ax1) / 2, (ay0 + ay1) / 2, base_z + height / 2 - 0.01), 0.0, concrete, owner))
    return Mesh.concat(parts)


def _frame(p0, p1, base_z: float):
    p0 = np.array([p0[0], p0[1], base_z], dtype=np.float64)
    p1 = np.array([p1[0], p1[1], base_z], dtype=np.float64)
    d = p1 - p0
    length = float(np.linalg.norm(d))
    if length <= 0:
        raise ValueError("p0 and p1 must differ")
    return p0, p1, d / length, length, float(np.arctan2(d[1], d[0]))


def wall(p0, p1, height: float, thickness: float = 0.3, base_z: float = 0.0, owner: int = STATIC) -> Mesh:
    """A concrete wall from ground point p0 to p1."""
    a, b, _, length, yaw = _frame(p0, p1, base_z)
    return box((length, thickness, height), (a + b) / 2 + height / 2 * Z, yaw, material_code("concrete"), owner)


def _posts(length: float, spacing: float) -> np.ndarray:
    n = max(int(np.ceil(length / spacing)), 1)
    return np.linspace(0.0, length, n + 1)


def fence(rng: np.random.Generator, p0, p1, height: float, base_z: float = 0.0, owner: int = STATIC) -> Mesh:
    """A chain-link fence: metal posts every 2-3 m, top and bottom rails, wire mesh between."""
    a, _, u, length, yaw = _frame(p0, p1, base_z)
    metal, wire = material_code("metal"), material_code("wire_mesh")
    r_post = rng.uniform(0.03, 0.04)
    parts = [cylinder(a + s * u, a + s * u + height * Z, r_post, 8, metal, owner)
             for s in _posts(length, rng.uniform(2.0, 3.0))]
    for z in (0.05, height - 0.03):
        parts.append(cylinder(a + z * Z, a + length * u + z * Z, 0.02, 6, metal, owner, caps=True))
    lat = np.cross(Z, u)  # left of p0 -> p1
    for side in (1.0, -1.0):  # two sheets, one facing each side
        p = a + 0.07 * Z + side * 0.001 * lat
        sheet = _rect(p, (height - 0.12) * Z, length * u, wire, owner)  # faces +lat
        if side < 0:
            sheet = _rect(p, length * u, (height - 0.12) * Z, wire, owner)
        parts.append(sheet)
    return Mesh.concat(parts)


def railing(rng: np.random.Generator, p0, p1, height: float = 1.0, base_z: float = 0.0, owner: int = STATIC) -> Mesh:
    """A metal railing: 5 cm posts every 1.5-2 m, a top rail and a mid rail."""
    a, b, u, length, yaw = _frame(p0, p1, base_z)
    metal = material_code("metal")
    t = rng.uniform(0.04, 0.06)
    parts = [box((t, t, height), a + s * u + height / 2 * Z, yaw, metal, owner)
             for s in _posts(length, rng.uniform(1.5, 2.0))]
    for z in (height - t / 2, height / 2):
        parts.append(box((length + t, t, t), (a + b) / 2 + z * Z, yaw, metal, owner))
    return Mesh.concat(parts)


# W-beam cross-section (lateral, z), counter-clockwise: the front ridges, then the back 4 mm behind
_W_FRONT = np.array([[0.0, 0.55], [0.08, 0.62], [0.03, 0.70], [0.08, 0.78], [0.0, 0.85]])
_W_PROFILE = np.concatenate([_W_FRONT, (_W_FRONT - [0.004, 0.0])[::-1]])


def _extrude(profile: np.ndarray, a, u, length: float, material: int, owner: int) -> Mesh:
    """A counter-clockwise (lateral, z) profile swept from a along u (lateral = z x u); open ends."""
    lat = np.cross(Z, u)
    ring = a + profile[:, :1] * lat + profile[:, 1:] * Z
    m = len(profile)
    vertices = np.concatenate([ring, ring + length * u])
    k = np.arange(m)
    k1 = (k + 1) % m
    faces = np.concatenate([np.column_stack([k, k1, m + k1]), np.column_stack([k, m + k1, m + k])])
    return Mesh(vertices, faces, material, owner)


def guard_rail(p0, p1, base_z: float = 0.0, owner: int = STATIC) -> Mesh:
    """A W-beam guard rail (0.3 m tall, 0.55-0.85 m up) on its left side of posts every 2 m."""
    a, _, u, length, yaw = _frame(p0, p1, base_z)
    metal = material_code("metal")
    lat = np.cross(Z, u)
    profile = _W_PROFILE.copy()
    area = 0.5 * np.sum(profile[:, 0] * np.roll(profile[:, 1], -1) - np.roll(profile[:, 0], -1) * profile[:, 1])
    if area < 0:
        profile = profile[::-1]
    parts = [_extrude(profile + [0.09, 0.0], a, u, length, metal, owner)]
    for s in _posts(length, 2.0):
        parts.append(box((0.1, 0.08, 0.8), a + s * u + 0.04 * lat + 0.4 * Z, yaw, metal, owner))
    return Mesh.concat(parts)
