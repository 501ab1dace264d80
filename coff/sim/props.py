"""Roadside clutter as triangle meshes: vegetation, street furniture, pedestrians, cyclists, bicycles.

A detector trained on a clean world fires on what real streets are full of: trees and hedges,
poles, signs, people.  Each function here builds one such item from a random generator and a
ground position ``(x, y, z)`` (``z`` = ground height there) and returns a :class:`Mesh` in world
coordinates, standing on ``z``.  All randomness comes from ``rng``: one seed, one item.

Vegetation is not a closed surface.  Foliage is many small leaf-clump triangles (random
orientation, 0.2-0.5 m) scattered through an irregular volume, denser towards the inside, so a
LiDAR gets returns at several depths and some rays pass through the canopy -- the partial
transparency of real foliage (:func:`leaf_clumps`).  Bicycle wheels are thin tyre rings with the
spokes left out, so most rays through a wheel go on.

Frames follow docs/conventions.md (x forward, y left, z up, yaw counter-clockwise from +x): every
item is built in its own frame (ground at z = 0, facing +x) and then turned and placed.
"""
from __future__ import annotations

import numpy as np

from coff.sim.materials import BARK, CLOTHING, CONCRETE, FOLIAGE, LAMP, METAL, PLASTIC, POLE, SIGN, SKIN, TYRE
from coff.sim.mesh import PERSON, STATIC, Mesh, box, cylinder, ellipsoid


LEAF_SIZE = (0.2, 0.5)  # edge length of a leaf-clump triangle, metres
CANOPY_MIN_HEIGHT = 2.4  # canopy bottom above the ground: trees overhang parked cars
TREE_MAX_FACES = 1500
__all__ = ["leaf_clumps", "tree", "hedge", "bush", "lamp_post", "sign", "traffic_light", "bollard", "bin",
           "pedestrian", "cyclist", "bicycle", "LEAF_SIZE", "CANOPY_MIN_HEIGHT"]


# ---------------------------------------------------------------------------------------------- helpers

def _place(mesh: Mesh, x: float, y: float, z: float, yaw: float = 0.0) -> Mesh:
    """The local-frame mesh turned by ``yaw`` and set down with its lowest vertex on ground ``z``."""
    lowest = mesh.vertices[:, 2].min()
    return mesh.transformed(yaw, (x, y, z - lowest))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _tube(p0, p1, r0: float, r1: float, segments: int = 6, material: int = 0, owner: int = STATIC,
          caps: bool = False) -> Mesh:
    """A tapered cylinder (frustum) from ``p0`` (radius ``r0``) to ``p1`` (radius ``r1``)."""
    p0, p1 = np.asarray(p0, dtype=np.float64), np.asarray(p1, dtype=np.float64)
    mesh = cylinder(p0, p1, r0, segments=segments, material=material, owner=owner, caps=caps)
    # mesh.cylinder lays out the p0 ring, then the p1 ring, then the two centres: narrow the p1 ring
    top = mesh.vertices[segments:2 * segments]
    mesh.vertices[segments:2 * segments] = p1 + (top - p1) * (r1 / r0)
    return mesh


def _disc(centre, normal, radius: float, segments: int, material: int, owner: int = STATIC) -> Mesh:
    """A flat regular polygon facing ``normal`` (one-sided: front winding)."""
    centre, normal = np.asarray(centre, dtype=np.float64), _unit(np.asarray(normal, dtype=np.float64))
    helper = np.array([0.0, 0.0, 1.0]) if abs(normal[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = _unit(np.cross(helper, normal))
    v = np.cross(normal, u)
    angle = np.arange(segments) * (2 * np.pi / segments)
    ring = centre + radius * (np.cos(angle)[:, None] * u + np.sin(angle)[:, None] * v)
    k = np.arange(segments)
    faces = np.column_stack([np.full(segments, segments), k, (k + 1) % segments])
    return Mesh(np.concatenate([ring, [centre]]), faces, material, owner)


def _torus(centre, major: float, minor: float, n_major: int, n_minor: int, material: int,
           owner: int = STATIC) -> Mesh:
    """A ring in the local x-z plane (axis along y): a wheel's tyre."""
    u = np.arange(n_major) * (2 * np.pi / n_major)
    v = np.arange(n_minor) * (2 * np.pi / n_minor)
    uu, vv = np.meshgrid(u, v, indexing="ij")
    rho = major + minor * np.cos(vv)
    vertices = np.stack([rho * np.cos(uu), minor * np.sin(vv), rho * np.sin(uu)], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = i * n_minor + j
    b = ((i + 1) % n_major) * n_minor + j
    c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = i * n_minor + (j + 1) % n_minor
    faces = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    return Mesh(vertices + np.asarray(centre, dtype=np.float64), faces, material, owner)


def _pitched_ellipsoid(centre, radii, pitch: float, material: int, owner: int) -> Mesh:
    """An ellipsoid whose z axis is tilted forward (towards +x) by ``pitch``."""
    mesh = ellipsoid((0.0, 0.0, 0.0), radii, segments=8, rings=4, material=material, owner=owner)
    c, s = np.cos(pitch), np.sin(pitch)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return Mesh(mesh.vertices @ R.T + np.asarray(centre, dtype=np.float64), mesh.faces, mesh.material, mesh.owner)


def _joint(p0, p2, l1: float, l2: float, bend) -> np.ndarray:
    """Where the middle joint (knee, elbow) of a two-segment limb from ``p0`` to ``p2`` sits, bent towards ``bend``."""
    p0, p2 = np.asarray(p0, dtype=np.float64), np.asarray(p2, dtype=np.float64)
    span = p2 - p0
    d = np.clip(np.linalg.norm(span), abs(l1 - l2) + 1e-6, (l1 + l2) * 0.999)
    direction = span / np.linalg.norm(span)
    along = (d * d + l1 * l1 - l2 * l2) / (2 * d)
    out = np.sqrt(max(l1 * l1 - along * along, 0.0))
    bend = np.asarray(bend, dtype=np.float64)
    perp = bend - direction * (bend @ direction)
    return p0 + along * direction + out * _unit(perp)


# ---------------------------------------------------------------------------------------------- vegetation

def _leaf_triangles(rng: np.random.Generator, positions: np.ndarray, size_range=LEAF_SIZE,
                    material: int = FOLIAGE) -> Mesh:
    """One randomly oriented, slightly irregular triangle around each position (vectorised)."""
    n = len(positions)
    normal = _unit(rng.normal(size=(n, 3)))
    helper = np.where(np.abs(normal[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    u = _unit(np.cross(helper, normal))
    v = np.cross(normal, u)
    size = rng.uniform(*size_range, size=n)
    # corners at increasing angles in the (u, v) plane -> counter-clockwise around the normal
    angle = rng.uniform(0, 2 * np.pi, size=(n, 1)) + np.arange(3) * (2 * np.pi / 3) \
        + rng.uniform(-0.35, 0.35, size=(n, 3))
    radius = size[:, None] / np.sqrt(3) * rng.uniform(0.75, 1.25, size=(n, 3))  # circumradius of edge `size`
    corners = positions[:, None] + radius[..., None] * (np.cos(angle)[..., None] * u[:, None]
                                                        + np.sin(angle)[..., None] * v[:, None])
    return Mesh(corners.reshape(-1, 3), np.arange(3 * n).reshape(n, 3), material, STATIC)


def leaf_clumps(rng: np.random.Generator, centres, radii, count: int, size_range=LEAF_SIZE) -> Mesh:
    """``count`` leaf-clump triangles scattered through the union of ellipsoids (``centres``, ``radii``: (K, 3)).

    Each ellipsoid gets clumps in proportion to its volume; within it the radial fraction is
    ``sqrt(u)``, a density that falls off as 1 / r from the centre (a dense core, a sparse fringe),
    so some rays cross the whole volume and the others stop at scattered depths.
    """
    centres = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    radii = np.asarray(radii, dtype=np.float64).reshape(-1, 3)
    volume = radii.prod(axis=1)
    which = rng.choice(len(centres), size=count, p=volume / volume.sum())
    direction = _unit(rng.normal(size=(count, 3)))
    fraction = np.sqrt(rng.random(count))
    positions = centres[which] + radii[which] * direction * fraction[:, None]
    return _leaf_triangles(rng, positions, size_range)


def tree(rng: np.random.Generator, x: float, y: float, z: float, scale: float = 1.0) -> Mesh:
    """A deciduous street tree: tapered bark trunk, a few branches, a see-through canopy of leaf clumps."""
    canopy_base = max(CANOPY_MIN_HEIGHT + 0.15, rng.uniform(2.6, 3.4) * scale)
    half_width = rng.uniform(1.5, 2.2) * scale  # of the canopy's main ellipsoid
    half_height = rng.uniform(1.2, 1.7) * scale
    canopy_centre = np.array([0.0, 0.0, canopy_base + half_height])
    # main crown plus 1-3 offset lobes: an irregular volume, not one smooth ellipsoid
    n_lobes = rng.integers(1, 4)
    offsets = rng.normal(size=(n_lobes, 3)) * np.array([0.6, 0.6, 0.35]) * half_width
    centres = np.concatenate([[canopy_centre], canopy_centre + offsets])
    radii = np.concatenate([[[half_width, half_width * rng.uniform(0.85, 1.15), half_height]],
                            rng.uniform(0.5, 0.8, size=(n_lobes, 1)) * [[half_width, half_width, half_height]]])
    trunk_radius = rng.uniform(0.12, 0.2) * scale
    trunk_top = canopy_centre + np.array([*rng.normal(0, 0.1, 2), 0.0])
    trunk = _tube((0.0, 0.0, 0.0), trunk_top, trunk_radius, 0.45 * trunk_radius, segments=8, material=BARK,
                  caps=True)
    n_branches = rng.integers(3, 6)
    heading = rng.uniform(0, 2 * np.pi) + np.arange(n_branches) * (2 * np.pi / n_branches)
    start_z = rng.uniform(canopy_base - 0.4, trunk_top[2] - 0.3, size=n_branches)
    reach = rng.uniform(0.5, 0.85, size=n_branches) * half_width
    branches = []
    for h, sz, r in zip(heading, start_z, reach):
        start = np.array([0.0, 0.0, sz])
        end = start + np.array([r * np.cos(h), r * np.sin(h), rng.uniform(0.4, 0.9) * r])
        branches.append(_tube(start, end, 0.35 * trunk_radius, 0.12 * trunk_radius, segments=6, material=BARK))
    wood = Mesh.concat([trunk, *branches])
    # clump count ~ scale^2 keeps the canopy's optical depth (clumps per m^3 x path length) the same
    count = min(int(round(rng.uniform(260, 320) * scale ** 2)), TREE_MAX_FACES - wood.n_faces)
    canopy = leaf_clumps(rng, centres, radii, count)
    lowest = canopy.vertices[:, 2].min()
    if lowest < canopy_base:  # the fringe's clumps never hang below the canopy base
        canopy.vertices[:, 2] += canopy_base - lowest
    return _place(Mesh.concat([wood, canopy]), x, y, z, rng.uniform(0, 2 * np.pi))


def hedge(rng: np.random.Generator, p0, p1, height: float, depth: float, z: float) -> Mesh:
    """A hedge along the ground segment ``p0`` -> ``p1``: leaf clumps filling a box, denser in its core."""
    p0, p1 = np.asarray(p0, dtype=np.float64)[:2], np.asarray(p1, dtype=np.float64)[:2]
    length = np.linalg.norm(p1 - p0)
    if length <= 0 or height <= 0 or depth <= 0:
        raise ValueError("hedge: need p0 != p1, height > 0 and depth > 0")
    count = max(int(round(48 * length)), 4)  # <= 60 triangles per metre
    size_max = LEAF_SIZE[1] / np.sqrt(3)
    # across and up: beta(1.6, 1.6) peaks in the middle (a dense core); along: uniform
    along = rng.uniform(-0.5, 0.5, count) * length
    across = (rng.beta(1.6, 1.6, count) - 0.5) * max(depth - size_max / 2, 0.05)
    up = size_max / 2 + rng.beta(2.0, 1.6, count) * max(height - size_max, 0.05)
    positions = np.column_stack([along, across, up])
    mesh = _leaf_triangles(rng, positions)
    centre = (p0 + p1) / 2
    yaw = np.arctan2(*(p1 - p0)[::-1])
    return _place(mesh, centre[0], centre[1], z, yaw)


def bush(rng: np.random.Generator, x: float, y: float, z: float, radius: float) -> Mesh:
    """A small irregular clump of leaves (``radius`` 0.4-1.2 m) sitting on the ground."""
    radius = float(np.clip(radius, 0.4, 1.2))
    n_lobes = rng.integers(2, 4)
    centres = rng.normal(size=(n_lobes, 3)) * [0.35 * radius, 0.35 * radius, 0.1 * radius]
    centres[:, 2] += 0.8 * radius
    radii = rng.uniform(0.6, 1.0, size=(n_lobes, 3)) * [radius, radius, 0.8 * radius]
    count = int(round(np.clip(120 * radius ** 2, 25, 180)))
    mesh = leaf_clumps(rng, centres, radii, count, (0.15, 0.35))
    return _place(mesh, x, y, z, rng.uniform(0, 2 * np.pi))


# ---------------------------------------------------------------------------------------------- street furniture

def lamp_post(rng: np.random.Generator, x: float, y: float, z: float, height: float) -> Mesh:
    """A street lamp: base, tapered pole, an arm out over the road and a lamp head (about 100 triangles)."""
    radius = rng.uniform(0.07, 0.11)
    base = cylinder((0.0, 0.0, 0.0), (0.0, 0.0, 0.5), radius * 1.6, segments=8, material=POLE)
    pole = _tube((0.0, 0.0, 0.5), (0.0, 0.0, height), radius, 0.6 * radius, segments=8, material=POLE, caps=True)
    arm_length = rng.uniform(0.8, 2.0)
    arm_end = np.array([arm_length, 0.0, height + rng.uniform(0.05, 0.3)])
    arm = cylinder((0.0, 0.0, height - 0.1), arm_end, 0.04, segments=6, material=METAL)
    head_size = np.array([rng.uniform(0.45, 0.7), rng.uniform(0.2, 0.3), 0.12])
    head = box(head_size, arm_end + [head_size[0] / 2 - 0.05, 0.0, -0.03], material=METAL)
    glow = box(head_size * [0.8, 0.8, 0.2], arm_end + [head_size[0] / 2 - 0.05, 0.0, -0.1], material=LAMP)
    mesh = Mesh.concat([base, pole, arm, head, glow])
    return _place(mesh, x, y, z, rng.uniform(0, 2 * np.pi))


def sign(rng: np.random.Generator, x: float, y: float, z: float, yaw: float) -> Mesh:
    """A road sign: a post and a retro-reflective plate (round, square or triangle) facing ``yaw``."""
    plate_centre_z = rng.uniform(2.0, 2.5)
    size = rng.uniform(0.6, 0.9)
    post_radius = 0.03
    post = cylinder((0.0, 0.0, 0.0), (0.0, 0.0, plate_centre_z + 0.2), post_radius, segments=6, material=POLE)
    shape = rng.choice(["round", "square", "triangle"])
    segments = {"round": 12, "square": 4, "triangle": 3}[shape]
    front_x = post_radius + 0.02
    centre = np.array([front_x, 0.0, plate_centre_z])
    front = _disc(centre, (1.0, 0.0, 0.0), size / 2, segments, SIGN)
    back = _disc(centre - [0.01, 0.0, 0.0], (-1.0, 0.0, 0.0), size / 2, segments, METAL)
    if shape == "square":  # _disc's square stands on a corner; turn it upright
        for part in (front, back):
            part.vertices = _roll(part.vertices, centre, np.pi / 4)
    elif shape == "triangle" and rng.random() < 0.5:  # warning triangles point up, yield triangles down
        for part in (front, back):
            part.vertices = _roll(part.vertices, centre, np.pi)
    return _place(Mesh.concat([post, front, back]), x, y, z, yaw)


def _roll(vertices: np.ndarray, centre, angle: float) -> np.ndarray:
    """Vertices turned by ``angle`` about the x axis through ``centre``."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    return (vertices - centre) @ R.T + centre


def traffic_light(rng: np.random.Generator, x: float, y: float, z: float, yaw: float) -> Mesh:
    """A pole-mounted traffic light: pole, signal housing facing ``yaw`` and three lamp lenses."""
    housing_bottom = rng.uniform(2.2, 2.8)
    housing = np.array([0.25, 0.35, 0.95])
    pole = cylinder((0.0, 0.0, 0.0), (0.0, 0.0, housing_bottom + housing[2]), rng.uniform(0.06, 0.09),
                    segments=8, material=POLE)
    front_x = 0.1 + housing[0]
    body = box(housing, (0.1 + housing[0] / 2, 0.0, housing_bottom + housing[2] / 2), material=METAL)
    lenses = [_disc((front_x + 0.005, 0.0, housing_bottom + housing[2] * f), (1.0, 0.0, 0.0), 0.1, 8, LAMP)
              for f in (0.2, 0.5, 0.8)]
    parts = [pole, body, *lenses]
    if rng.random() < 0.4:  # a second head facing the other way
        back = Mesh.concat([body, *lenses])
        parts.append(back.transformed(np.pi))
    return _place(Mesh.concat(parts), x, y, z, yaw)


def bollard(rng: np.random.Generator, x: float, y: float, z: float) -> Mesh:
    """A bollard: a short post, concrete or metal, often with a reflective band."""
    radius = rng.uniform(0.06, 0.12)
    height = rng.uniform(0.75, 1.0)
    material = CONCRETE if rng.random() < 0.4 else METAL
    parts = [cylinder((0.0, 0.0, 0.0), (0.0, 0.0, height), radius, segments=8, material=material)]
    if rng.random() < 0.6:
        band_z = height * 0.8
        parts.append(cylinder((0.0, 0.0, band_z), (0.0, 0.0, band_z + 0.06), radius * 1.02, segments=8,
                              material=SIGN, caps=False))
    return _place(Mesh.concat(parts), x, y, z)


def bin(rng: np.random.Generator, x: float, y: float, z: float) -> Mesh:
    """A litter bin: a wheelie bin, a round bin or a concrete planter-style bin."""
    kind = rng.integers(3)
    yaw = rng.uniform(0, 2 * np.pi)
    if kind == 0:  # wheelie bin with a lid
        size = np.array([rng.uniform(0.55, 0.75), rng.uniform(0.5, 0.6), rng.uniform(0.95, 1.1)])
        mesh = Mesh.concat([box(size, (0.0, 0.0, size[2] / 2), material=PLASTIC),
                            box(size * [1.05, 1.05, 0.05], (0.0, 0.0, size[2] + 0.025), material=PLASTIC)])
    elif kind == 1:  # round bin on a post
        radius, top = rng.uniform(0.2, 0.3), rng.uniform(0.9, 1.1)
        mesh = Mesh.concat([cylinder((0.0, 0.0, 0.0), (0.0, 0.0, top - 0.2), 0.04, segments=6, material=POLE),
                            cylinder((radius + 0.04, 0.0, top - 0.6), (radius + 0.04, 0.0, top), radius,
                                     segments=10, material=METAL)])
    else:  # concrete bin
        radius, top = rng.uniform(0.3, 0.4), rng.uniform(0.7, 0.9)
        mesh = cylinder((0.0, 0.0, 0.0), (0.0, 0.0, top), radius, segments=10, material=CONCRETE)
    return _place(mesh, x, y, z, yaw)


# ---------------------------------------------------------------------------------------------- people and bicycles

def _upper_body(rng: np.random.Generator, H: float, hip, lean: float, hands) -> Mesh:
    """Torso, neck, head and arms of a person of height ``H`` from ``hip`` (pelvis centre), leaning forward by ``lean``."""
    hip = np.asarray(hip, dtype=np.float64)
    up = np.array([np.sin(lean), 0.0, np.cos(lean)])
    torso_length = 0.3 * H
    shoulder_mid = hip + torso_length * up
    torso = _pitched_ellipsoid(hip + up * torso_length * 0.5, (0.07 * H, 0.11 * H, 0.5 * torso_length + 0.03),
                               lean, CLOTHING, PERSON)
    head_radii = np.array([0.06, 0.05, 0.065]) * H
    head_centre = shoulder_mid + up * (0.03 * H) + [0.0, 0.0, 0.03 * H + head_radii[2]]
    neck = _tube(shoulder_mid, head_centre, 0.025 * H, 0.022 * H, material=SKIN, owner=PERSON)
    head = ellipsoid(head_centre, head_radii, segments=8, rings=4, material=SKIN, owner=PERSON)
    sleeve = SKIN if rng.random() < 0.3 else CLOTHING
    upper_arm, forearm = 0.17 * H, 0.16 * H
    parts = [torso, neck, head]
    for side, hand in zip((1.0, -1.0), hands):
        shoulder = shoulder_mid + [0.0, side * 0.12 * H, -0.02 * H]
        elbow = _joint(shoulder, hand, upper_arm, forearm, bend=(-0.6, side * 0.3, -1.0))
        parts += [_tube(shoulder, elbow, 0.024 * H, 0.02 * H, material=CLOTHING, owner=PERSON),
                  _tube(elbow, hand, 0.02 * H, 0.017 * H, material=sleeve, owner=PERSON),
                  box((0.05 * H, 0.02 * H, 0.05 * H), hand, material=SKIN, owner=PERSON)]
    return Mesh.concat(parts)


def _legs(H: float, hips, feet, bend) -> Mesh:
    """Thighs, shins and shoes from each hip joint to each ankle."""
    thigh, shin = 0.245 * H, 0.245 * H
    parts = []
    for hip_joint, ankle in zip(hips, feet):
        knee = _joint(hip_joint, ankle, thigh, shin, bend)
        parts += [_tube(hip_joint, knee, 0.04 * H, 0.032 * H, material=CLOTHING, owner=PERSON),
                  _tube(knee, ankle, 0.032 * H, 0.024 * H, material=CLOTHING, owner=PERSON),
                  box((0.15 * H, 0.055 * H, 0.04 * H), np.asarray(ankle) + [0.035 * H, 0.0, -0.02 * H],
                      material=CLOTHING, owner=PERSON)]
    return Mesh.concat(parts)


def pedestrian(rng: np.random.Generator, x: float, y: float, z: float, yaw: float) -> Mesh:
    """A person (1.5-1.95 m tall) walking or standing, facing ``yaw``; owner PERSON (about 250 triangles)."""
    H = rng.uniform(1.6, 1.9)
    walking = rng.random() < 0.65
    leg = 0.49 * H
    stride = rng.uniform(0.25, 0.4) * leg if walking else rng.uniform(0.0, 0.05) * leg  # half the step length
    ankle_z = 0.04 * H
    hip_z = ankle_z + np.sqrt((0.98 * leg) ** 2 - stride ** 2)
    hip = np.array([0.0, 0.0, hip_z])
    hips = [hip + [0.0, 0.05 * H, 0.0], hip - [0.0, 0.05 * H, 0.0]]
    feet = [[stride, 0.055 * H, ankle_z], [-stride, -0.055 * H, ankle_z]]
    if rng.random() < 0.5:  # which foot is forward
        feet = [[-f[0], f[1], f[2]] for f in feet]
    legs = _legs(H, hips, feet, bend=(1.0, 0.0, 0.0))
    # arms swing against the legs
    arm = 0.33 * H * 0.97
    shoulder_z = hip_z + 0.28 * H
    hands = []
    for side, foot in zip((1.0, -1.0), feet):
        swing = -np.arctan2(foot[0], leg) * 0.8
        hands.append([arm * np.sin(swing) + 0.04 * H, side * 0.14 * H, shoulder_z - arm * np.cos(swing) * 0.97])
    body = _upper_body(rng, H, hip, rng.uniform(-0.03, 0.08), hands)
    return _place(Mesh.concat([legs, body]), x, y, z, yaw)


def _bicycle_local(rng: np.random.Generator, owner: int, saddle_reach: float | None = None):
    """A bicycle in its own frame (ground at z = 0, facing +x), with the saddle, grip and pedal positions.

    Wheels are three-sided tyre rings (no spokes: most rays through a wheel pass on); nine thin
    metal tubes make the frame, fork and stem.  About 240 triangles.
    """
    wheelbase = rng.uniform(1.02, 1.08)
    rim = rng.uniform(0.315, 0.33)
    tyre = 0.018
    hub_z = rim + tyre
    rear, front = np.array([-wheelbase / 2, 0.0, hub_z]), np.array([wheelbase / 2, 0.0, hub_z])
    wheels = [_torus(c, rim, tyre, 12, 3, TYRE, owner) for c in (rear, front)]
    bracket = rear + [0.42, 0.0, -0.06]
    seat_dir = np.array([-np.sin(0.3), 0.0, np.cos(0.3)])
    if saddle_reach is None:
        saddle_reach = rng.uniform(0.62, 0.75)
    seat_cluster = bracket + 0.5 * seat_dir
    saddle = bracket + saddle_reach * seat_dir
    head_bottom = front + [-0.12, 0.0, 0.3]
    head_top = front + [-0.17, 0.0, 0.5]
    bar = head_top + [-0.05, 0.0, rng.uniform(0.08, 0.18)]
    tube = 0.017
    tubes = [(seat_cluster, head_top), (bracket, head_bottom), (bracket, saddle), (bracket, rear),
             (seat_cluster, rear), (head_bottom, front), (head_bottom, head_top), (head_top, bar)]
    parts = wheels + [cylinder(a, b, tube, segments=4, material=METAL, owner=owner, caps=False) for a, b in tubes]
    grips = [bar + [0.0, 0.28, 0.0], bar - [0.0, 0.28, 0.0]]
    parts.append(cylinder(grips[0], grips[1], 0.013, segments=4, material=METAL, owner=owner, caps=False))
    parts.append(box((0.26, 0.14, 0.05), saddle + [0.0, 0.0, 0.03], material=PLASTIC, owner=owner))
    crank = rng.uniform(0, 2 * np.pi)
    arm = 0.17 * np.array([np.cos(crank), 0.0, np.sin(crank)])
    pedals = [bracket + arm + [0.0, 0.1, 0.0], bracket - arm - [0.0, 0.1, 0.0]]
    parts.append(cylinder(pedals[0], pedals[1], 0.015, segments=4, material=METAL, owner=owner, caps=False))
    return Mesh.concat(parts), saddle + [0.0, 0.0, 0.06], grips, pedals


def bicycle(rng: np.random.Generator, x: float, y: float, z: float, yaw: float) -> Mesh:
    """A parked bicycle (about 1.75 m long, wheels ~0.34 m radius) facing ``yaw``; owner STATIC."""
    mesh, _, _, _ = _bicycle_local(rng, STATIC)
    return _place(mesh, x, y, z, yaw)


def cyclist(rng: np.random.Generator, x: float, y: float, z: float, yaw: float) -> Mesh:
    """A bicycle and its seated rider, heading ``yaw``; all owner PERSON (about 490 triangles)."""
    H = rng.uniform(1.6, 1.9)
    leg = 0.49 * H
    crank = 0.17
    # saddle height from the rider's leg: the knee stays a little bent at the bottom of the stroke
    bike, seat, grips, pedals = _bicycle_local(rng, PERSON, saddle_reach=0.95 * leg + 0.04 * H - crank)
    hips = [seat + [0.0, 0.05 * H, 0.0], seat - [0.0, 0.05 * H, 0.0]]
    feet = [p + [0.0, 0.0, 0.045 * H] for p in pedals]
    legs = _legs(H, hips, feet, bend=(1.0, 0.0, 0.3))
    body = _upper_body(rng, H, seat, rng.uniform(0.35, 0.7), grips)
    return _place(Mesh.concat([bike, legs, body]), x, y, z, yaw)
