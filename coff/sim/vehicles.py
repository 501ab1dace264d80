"""Procedural vehicle meshes: cars, vans and trucks shaped the way a LiDAR sees them.

A box-shaped car gives a box-shaped point cloud, and a detector trained on those learns corners
that real cars do not have.  Here a body is lofted from rounded cross-sections along x, under a
side-view profile with a sloping bonnet, a raked windscreen, a curved roof and a rear that depends
on the body type (a sedan's boot step, a hatchback's short tail, the long roof of a wagon, SUV or
van; a truck is a cab and a separate cargo box).  The greenhouse is glass with an interior block
behind it, so rays that pass the glass stop on the seats as they do on a real car, and the wheels
stand in arches that leave them visible from the side.

Every proportion is drawn from the caller's ``rng`` (never the global one), so the same seed gives
the same vehicle.  Frame: x forward, y left, z up; the origin is the centre of the nominal
``length x width`` box in plan, with z = 0 on the ground.  Everything lies inside that box and under
``height`` except the wing mirrors, which stick out up to 0.25 m on each side.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from coff.sim.materials import GLASS, INTERIOR, LAMP, PLASTIC, PLATE, RIM, TYRE
from coff.sim.mesh import Mesh, box, cylinder

BODY_TYPES = ("sedan", "hatchback", "wagon", "suv", "van", "truck")
KIND_BODIES = {"car": ("sedan", "hatchback", "wagon", "suv"), "van": ("van",), "truck": ("truck",)}

_INSET = 0.05  # m between the nominal ends and the body's end faces: the bumpers fill it
_ARCH_REACH = 1.2  # the arch's half-length over a wheel, in wheel radii
_ARCH_GAP = 0.05  # m of air between the tyre's top and the arch
_BONNET_CROWN = 0.05  # m the middle of a bonnet or boot lid stands above the beltline
_CORNER = 0.3  # m over which the body narrows towards each end (rounded corners in plan)
_TYRE_SEGMENTS = 10
_RIM_SEGMENTS = 8


@dataclass(frozen=True)
class _Shape:
    """Ranges (low, high) one body type draws its proportions from; ``s`` is the share of the body
    length counted from the front."""

    bonnet: tuple  # s of the cowl, where the bonnet meets the windscreen
    screen: tuple  # s run of the windscreen (its rake follows from the rise over this run)
    roof_end: tuple  # s where the roof ends
    belt: tuple  # beltline (lower edge of the side windows) as a share of the height
    clearance: tuple  # m from the ground to the underbody
    radius: tuple  # wheel radius, m
    nose_drop: tuple  # m the bonnet falls from the cowl to the nose
    crown: tuple  # m the roof's middle stands above its ends
    tumble: tuple  # half-width share at the top of the side windows (the greenhouse leans in)
    roof_edge: tuple  # half-width share where the roof's rounded edge meets its top
    rear: str  # "boot" (sedan step), "hatch" (short sloping tail), "tailgate" (near-vertical)
    tail: tuple  # boot: deck above the belt (m); hatch: tail above the belt (share of the
    #              greenhouse); tailgate: how far the roof falls to the tailgate (m)
    overhang: tuple  # m from the nominal front to the front axle
    rear_overhang: tuple  # m from the nominal rear to the rear axle


_SHAPES = {
    "sedan": _Shape((.23, .28), (.15, .19), (.70, .75), (.60, .66), (.13, .17), (.30, .36), (.12, .20),
                    (.03, .05), (.84, .88), (.58, .66), "boot", (.04, .10), (.80, .95), (.85, 1.05)),
    "hatchback": _Shape((.20, .25), (.16, .20), (.80, .86), (.58, .64), (.13, .17), (.30, .35), (.10, .18),
                        (.03, .05), (.84, .88), (.58, .66), "hatch", (.10, .25), (.75, .90), (.55, .75)),
    "wagon": _Shape((.22, .27), (.15, .18), (.92, .95), (.58, .64), (.13, .17), (.31, .37), (.12, .18),
                    (.03, .05), (.84, .88), (.60, .68), "tailgate", (.10, .18), (.80, .95), (.90, 1.10)),
    "suv": _Shape((.20, .25), (.12, .15), (.92, .95), (.60, .66), (.18, .24), (.35, .40), (.05, .12),
                  (.02, .04), (.88, .92), (.70, .78), "tailgate", (.05, .12), (.80, .95), (.80, 1.00)),
    "van": _Shape((.10, .15), (.10, .13), (.95, .97), (.44, .52), (.15, .20), (.32, .38), (.15, .30),
                  (.02, .04), (.90, .93), (.72, .80), "tailgate", (.03, .06), (.85, 1.00), (.80, 1.10)),
}


@dataclass(frozen=True)
class _Profile:
    """One lofted body with every proportion fixed: its side view and its cross-section."""

    x_front: float  # end faces of the body
    x_rear: float
    knots: np.ndarray  # (K,) s of the profile's corners: nose, cowl, roof front, roof rear, ...
    heights: np.ndarray  # (K,) z of the top at the knots
    bulge: np.ndarray  # (K-1,) how far each segment's middle rises above its chord (curved panels)
    glazing: np.ndarray  # (K-1,) 0 painted, 1 side windows only, 2 windscreen / rear window
    belt: float
    clearance: float
    half_width: float
    wheels_x: np.ndarray  # axles under this body (arches)
    radius: float
    tumble: float
    roof_edge: float
    rounding: float  # m radius of the lower body's edges
    glass_tail: bool  # the rear face's upper half is the tailgate's window

    def x(self, s: np.ndarray) -> np.ndarray:
        return self.x_front - s * (self.x_front - self.x_rear)

    def top(self, s: np.ndarray) -> np.ndarray:
        """Height of the body's top centreline: chords between the knots, each bowed by its bulge."""
        i = np.clip(np.searchsorted(self.knots, s, side="right") - 1, 0, len(self.knots) - 2)
        t = (s - self.knots[i]) / (self.knots[i + 1] - self.knots[i])
        return self.heights[i] + (self.heights[i + 1] - self.heights[i]) * t + 4 * self.bulge[i] * t * (1 - t)

    def underside(self, x: np.ndarray) -> np.ndarray:
        """The body's lower edge: the ground clearance, lifted into an elliptic arch over each wheel
        so that the tyre shows whole from the side."""
        d = np.abs(x[:, None] - self.wheels_x[None, :]) / (_ARCH_REACH * self.radius)  # (S, W)
        arch = self.radius + (self.radius + _ARCH_GAP) * np.sqrt(np.clip(1 - d ** 2, 0, None))
        return np.maximum(self.clearance, np.where(d < 1, arch, 0.0).max(1, initial=0.0))

    def belt_at(self, s: np.ndarray, top: np.ndarray, bottom: np.ndarray) -> np.ndarray:
        """The shoulder line: the beltline, pushed down under a low bonnet or boot lid and kept above
        the lower edge's rounding."""
        return np.maximum(np.minimum(self.belt, top - _BONNET_CROWN), bottom + self.rounding + 0.04)


def sample_body(kind: str, rng: np.random.Generator) -> str:
    """A body type for a vehicle kind (car / van / truck), uniform over the kind's types."""
    if kind not in KIND_BODIES:
        raise ValueError(f"unknown vehicle kind {kind!r}; known: {', '.join(KIND_BODIES)}")
    bodies = KIND_BODIES[kind]
    return bodies[int(rng.integers(len(bodies)))]


def vehicle_mesh(body: str, length: float, width: float, height: float, rng: np.random.Generator,
                 paint: int) -> Mesh:
    """A vehicle of type ``body`` filling the nominal ``length x width x height`` box (owner 0)."""
    if body not in BODY_TYPES:
        raise ValueError(f"unknown body type {body!r}; known: {', '.join(BODY_TYPES)}")
    if min(length, width, height) <= 0:
        raise ValueError("vehicle_mesh: length, width and height must be positive")
    mesh = _truck(length, width, height, rng, paint) if body == "truck" else \
        _car(body, length, width, height, rng, paint)
    return mesh.with_owner(0)


def _u(rng: np.random.Generator, bounds: tuple) -> float:
    return float(rng.uniform(*bounds))


def _car(body: str, length: float, width: float, height: float, rng: np.random.Generator, paint: int) -> Mesh:
    """A one-piece body (sedan, hatchback, wagon, SUV, van) with its wheels and trim."""
    p = _car_profile(_SHAPES[body], length, width, height, rng)
    cowl_x = float(p.x(p.knots[1]))
    return Mesh.concat([
        _loft(p, paint), _interior(p),
        _wheels(p.wheels_x, p.radius, width / 2, 0.2),
        _mirrors(cowl_x - 0.12, p.belt + 0.03, p.belt + 0.15, width / 2, _u(rng, (.17, .21)), 0.10),
        _lofted_end(p, 1, length / 2, (0.50, 0.82)), _lofted_end(p, -1, -length / 2, (0.60, 0.88)),
    ])


def _car_profile(sh: _Shape, length: float, width: float, height: float, rng: np.random.Generator) -> _Profile:
    """Draw one body's proportions from its type's ranges."""
    belt = _u(rng, sh.belt) * height
    clearance = _u(rng, sh.clearance)
    rounding = _u(rng, (.06, .08))
    # the arch (2 r + gap) and the lower edge's rounding must stay under the beltline
    radius = min(_u(rng, sh.radius), (belt - _ARCH_GAP - rounding - 0.04) / 2)
    cowl = _u(rng, sh.bonnet)
    roof_front = cowl + _u(rng, sh.screen)
    roof_rear = max(_u(rng, sh.roof_end), roof_front + 0.15)
    z_cowl = belt + _u(rng, (.02, .06))
    z_nose = max(z_cowl - _u(rng, sh.nose_drop), clearance + 0.3)
    crown = _u(rng, sh.crown)
    z_roof = height - crown
    if sh.rear == "boot":
        deck = min(roof_rear + _u(rng, (.10, .13)), 0.93)
        z_deck = belt + _u(rng, sh.tail)
        knots, heights = [deck, 1.0], [z_deck, z_deck - 0.04]
        bulge, glazing = [0.02, 0.01], [2, 0]
    elif sh.rear == "hatch":
        z_tail = belt + _u(rng, sh.tail) * (height - belt)
        knots, heights = [roof_rear + 0.8 * (1 - roof_rear), 1.0], [z_tail + 0.3 * (z_roof - z_tail), z_tail]
        bulge, glazing = [0.03, 0.0], [2, 0]
    else:  # tailgate
        knots, heights, bulge, glazing = [1.0], [z_roof - _u(rng, sh.tail)], [0.0], [2]
    x_front, x_rear = length / 2 - _INSET, -length / 2 + _INSET
    wheels = np.array([length / 2 - _u(rng, sh.overhang), -length / 2 + _u(rng, sh.rear_overhang)])
    return _Profile(
        x_front=x_front, x_rear=x_rear,
        knots=np.array([0.0, cowl, roof_front, roof_rear] + knots),
        heights=np.array([z_nose, z_cowl, z_roof, z_roof] + heights),
        bulge=np.array([0.03, 0.02, crown] + bulge), glazing=np.array([0, 2, 1] + glazing),
        belt=belt, clearance=clearance, half_width=width / 2, wheels_x=wheels, radius=radius,
        tumble=_u(rng, sh.tumble), roof_edge=_u(rng, sh.roof_edge), rounding=rounding,
        glass_tail=sh.rear == "tailgate")


def _truck(length: float, width: float, height: float, rng: np.random.Generator, paint: int) -> Mesh:
    """A cab-over truck: a lofted cab, a gap, a box cargo body on a chassis, six wheels."""
    cab_length = _u(rng, (2.0, 2.4))
    cab_height = height * _u(rng, (.80, .90))
    radius = _u(rng, (.48, .55))
    clearance = _u(rng, (.35, .45))
    rounding = _u(rng, (.05, .07))
    belt = max(cab_height * _u(rng, (.55, .60)), 2 * radius + _ARCH_GAP + rounding + 0.06)
    z_cowl = belt + _u(rng, (.02, .05))
    crown = _u(rng, (.03, .06))
    cowl = _u(rng, (.03, .06))
    front_axle = length / 2 - _u(rng, (1.1, 1.3))
    cab = _Profile(
        x_front=length / 2 - _INSET, x_rear=length / 2 - cab_length,
        knots=np.array([0.0, cowl, cowl + _u(rng, (.05, .08)), _u(rng, (.95, .97)), 1.0]),
        heights=np.array([z_cowl - _u(rng, (.05, .10)), z_cowl, cab_height - crown, cab_height - crown,
                          cab_height - crown - _u(rng, (.02, .05))]),
        bulge=np.array([0.02, 0.01, crown, 0.0]), glazing=np.array([0, 2, 1, 0]),
        belt=belt, clearance=clearance, half_width=width / 2, wheels_x=np.array([front_axle]), radius=radius,
        tumble=_u(rng, (.94, .96)), roof_edge=_u(rng, (.80, .85)), rounding=rounding, glass_tail=False)
    cargo_front = cab.x_rear - _u(rng, (.15, .30))
    cargo_bottom = 2 * radius + 0.15
    rear_axle = -length / 2 + _u(rng, (1.2, 1.6))
    axles = np.array([front_axle, rear_axle + _u(rng, (1.30, 1.40)), rear_axle])
    cargo_rear = -length / 2 + 0.01
    chassis_front = cab.x_rear + 0.3
    return Mesh.concat([
        _loft(cab, paint), _interior(cab),
        box((cargo_front - cargo_rear, width, height - cargo_bottom),
            ((cargo_front + cargo_rear) / 2, 0.0, (height + cargo_bottom) / 2), material=paint),
        box((chassis_front - cargo_rear - 0.3, 0.84, cargo_bottom - radius),
            ((chassis_front + cargo_rear + 0.3) / 2, 0.0, (cargo_bottom + radius) / 2), material=PLASTIC),
        _wheels(axles, radius, width / 2, 0.35),
        _mirrors(float(cab.x(cab.knots[1])) - 0.10, belt, belt + 0.40, width / 2, _u(rng, (.20, .23)), 0.12),
        _lofted_end(cab, 1, length / 2, (0.55, 0.85)),
        _end_trim(-1, cargo_rear, -length / 2, width / 2, (0.45, 0.62),
                  (cargo_bottom + 0.05, cargo_bottom + 0.20), (0.65, 0.90)),
    ])


def _stations(p: _Profile) -> np.ndarray:
    """Where the cross-sections go (s): the profile's knots, the roof's curve, the rounded corners
    and five per wheel arch; a station closer than 3 cm to a kept one is dropped."""
    body_length = p.x_front - p.x_rear
    roof = [p.knots[i] + (p.knots[i + 1] - p.knots[i]) * f
            for i in np.flatnonzero(p.glazing == 1) for f in (0.25, 0.5, 0.75)]
    corners = [_CORNER * 0.4 / body_length, 1 - _CORNER * 0.4 / body_length]
    arches = [(p.x_front - x - d * p.radius) / body_length
              for x in p.wheels_x for d in (-1.22, -0.8, 0.0, 0.8, 1.22)]
    kept = list(p.knots)
    for s in roof + corners + arches:
        if 0 < s < 1 and np.min(np.abs(np.array(kept) - s)) * body_length > 0.03:
            kept.append(s)
    return np.sort(np.array(kept))


def _rings(p: _Profile, s: np.ndarray) -> np.ndarray:
    """(S, 13, 3) cross-sections: a rounded lower body up to the beltline, then the greenhouse (or a
    bonnet's crown) leaning in to a rounded roof.  Points run from the bottom on the right (-y) over
    the top to the bottom on the left."""
    x = p.x(s)
    bottom = p.underside(x)
    top = p.top(s)
    belt = p.belt_at(s, top, bottom)
    top = np.maximum(top, belt + 0.03)
    to_end = np.minimum(p.x_front - x, x - p.x_rear)
    half = p.half_width * (1 - 0.1 * np.clip(1 - to_end / _CORNER, 0, 1) ** 2)  # rounded corners in plan
    glass_height = (top - belt)[:, None]
    side_y = np.column_stack([half - p.rounding, half[:, None] * [1.0, 1.0, 0.96, p.tumble, p.roof_edge]])
    side_z = np.column_stack([bottom, bottom + p.rounding, belt, belt[:, None] + glass_height * [0.06, 0.80, 0.95]])
    y = np.column_stack([-side_y, np.zeros(len(s)), side_y[:, ::-1]])
    z = np.column_stack([side_z, top, side_z[:, ::-1]])
    return np.stack([np.broadcast_to(x[:, None], y.shape), y, z], axis=-1)


_WINDOW_SEGMENTS = np.isin(np.arange(12), (3, 8))  # ring segment k joins points k and k+1; 12 closes it
_UPPER_SEGMENTS = (np.arange(13) >= 3) & (np.arange(13) <= 8)


def _loft(p: _Profile, paint: int) -> Mesh:
    """The body skin: quads between consecutive cross-sections, fans closing both ends; the
    greenhouse's panels are glass."""
    s = _stations(p)
    rings = _rings(p, s)
    n_st, n_pt = rings.shape[:2]
    idx = np.arange(n_st * n_pt).reshape(n_st, n_pt)
    nxt = np.roll(idx, -1, axis=1)
    a, b, c, d = idx[:-1], nxt[:-1], nxt[1:], idx[1:]  # (S-1, 13) corners of each quad
    middle = (s[:-1] + s[1:]) / 2
    glazing = p.glazing[np.clip(np.searchsorted(p.knots, middle, side="right") - 1, 0, len(p.glazing) - 1)]
    window = np.append(_WINDOW_SEGMENTS, False)
    glass = ((glazing[:, None] == 1) & window) | ((glazing[:, None] == 2) & _UPPER_SEGMENTS)
    skin = np.where(glass, GLASS, paint).ravel()
    front, rear = n_st * n_pt, n_st * n_pt + 1
    k, k1 = np.arange(n_pt), (np.arange(n_pt) + 1) % n_pt
    faces = np.concatenate([
        np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3),
        np.column_stack([np.full(n_pt, front), idx[0, k1], idx[0, k]]),
        np.column_stack([np.full(n_pt, rear), idx[-1, k], idx[-1, k1]]),
    ])
    tail = np.where(_UPPER_SEGMENTS & p.glass_tail, GLASS, paint)
    material = np.concatenate([skin, skin, np.full(n_pt, paint), tail])
    vertices = np.concatenate([rings.reshape(-1, 3), [rings[0].mean(0), rings[-1].mean(0)]])
    return Mesh(vertices, faces, material, 0)


def _interior(p: _Profile) -> Mesh:
    """Seats and dashboard as one block inside the cabin, up to about the middle of the side windows,
    kept clear of the glass and of the floor over the wheel arches."""
    s = np.linspace(0.0, 1.0, 201)
    top_line = p.top(s)
    z_top = p.belt + 0.55 * (top_line.max() - p.belt)
    under_roof = p.x(s[top_line >= z_top + 0.08])
    x0, x1 = under_roof.min() + 0.05, under_roof.max() - 0.05
    z_floor = p.underside(np.linspace(x0, x1, 50)).max() + 0.04
    if x1 - x0 < 0.1 or z_top - z_floor < 0.05:
        return Mesh()
    return box((x1 - x0, 1.44 * p.half_width, z_top - z_floor), ((x0 + x1) / 2, 0.0, (z_top + z_floor) / 2),
               material=INTERIOR)


def _facing(mesh: Mesh, direction) -> Mesh:
    """The mesh with every triangle wound so its normal points along ``direction``."""
    flip = mesh.normals() @ np.asarray(direction, dtype=np.float64) < 0
    faces = np.where(flip[:, None], mesh.faces[:, ::-1], mesh.faces)
    return Mesh(mesh.vertices, faces, mesh.material, mesh.owner)


def _panel_x(x: float, y0: float, y1: float, z0: float, z1: float, sign: int, material: int) -> Mesh:
    """A flat rectangle in the plane x = ``x`` facing ``sign`` * x (lamps, plates)."""
    corners = [[x, y0, z0], [x, y1, z0], [x, y1, z1], [x, y0, z1]]
    return _facing(Mesh(corners, [[0, 1, 2], [0, 2, 3]], material, 0), (sign, 0, 0))


def _wheels(axles_x: np.ndarray, radius: float, half_width: float, tyre_width: float) -> Mesh:
    """A tyre (cylinder along y, touching z = 0) and an outer rim disc at each end of each axle."""
    angle = np.arange(_RIM_SEGMENTS) * (2 * np.pi / _RIM_SEGMENTS)
    disc_faces = np.column_stack([np.zeros(_RIM_SEGMENTS), 1 + np.arange(_RIM_SEGMENTS),
                                  1 + (np.arange(_RIM_SEGMENTS) + 1) % _RIM_SEGMENTS])
    parts = []
    for x in axles_x:
        for side in (1.0, -1.0):
            outer = side * (half_width - 0.02)
            parts.append(cylinder((x, outer - side * tyre_width, radius), (x, outer, radius), radius,
                                  segments=_TYRE_SEGMENTS, material=TYRE, owner=0))
            rim_y = side * (half_width - 0.012)
            ring = np.column_stack([x + 0.62 * radius * np.cos(angle), np.full(_RIM_SEGMENTS, rim_y),
                                    radius + 0.62 * radius * np.sin(angle)])
            parts.append(_facing(Mesh(np.vstack([[x, rim_y, radius], ring]), disc_faces, RIM, 0), (0, side, 0)))
    return Mesh.concat(parts)


def _mirrors(x: float, z0: float, z1: float, half_width: float, reach: float, depth: float) -> Mesh:
    """Two wing-mirror housings at the A-pillars, sticking ``reach`` m out of the body's sides."""
    inner = 0.85 * half_width
    size = (depth, half_width + reach - inner, z1 - z0)
    return Mesh.concat([box(size, (x, side * (inner + half_width + reach) / 2, (z0 + z1) / 2), material=PLASTIC,
                            owner=0) for side in (1, -1)])


def _lofted_end(p: _Profile, sign: int, x_end: float, lamp_y: tuple) -> Mesh:
    """Bumper, lamps and plate on a lofted body's front (``sign`` = 1) or rear (-1) face, placed in
    the band between its lower edge and its shoulder."""
    s = np.array([0.0 if sign > 0 else 1.0])
    x_face = float(p.x(s)[0])
    bottom = float(p.underside(p.x(s))[0])
    belt = float(p.belt_at(s, p.top(s), p.underside(p.x(s)))[0])
    lamp_low = bottom + 0.6 * (belt - bottom)
    return _end_trim(sign, x_face, x_end, 0.9 * p.half_width, (bottom + 0.03, lamp_low - 0.03),
                     (lamp_low, belt - 0.02), lamp_y)


def _end_trim(sign: int, x_face: float, x_end: float, half: float, bumper_z: tuple, lamp_z: tuple,
              lamp_y: tuple) -> Mesh:
    """A bumper from inside the end face to 1 cm short of the nominal end, two lamps on the face and
    the licence plate on the bumper (``sign`` = 1 front, -1 rear)."""
    x_outer = x_end - sign * 0.01
    x_inner = x_face - sign * 0.10
    bumper = box((abs(x_outer - x_inner), 1.84 * half, bumper_z[1] - bumper_z[0]),
                 ((x_outer + x_inner) / 2, 0.0, sum(bumper_z) / 2), material=PLASTIC, owner=0)
    lamps = [_panel_x(x_face + sign * 0.004, side * lamp_y[0] * half, side * lamp_y[1] * half, *lamp_z, sign, LAMP)
             for side in (1, -1)]
    plate_half = min(0.055, (bumper_z[1] - bumper_z[0]) / 2 - 0.015)
    z_plate = sum(bumper_z) / 2
    plate = _panel_x(x_end - sign * 0.005, -0.26, 0.26, z_plate - plate_half, z_plate + plate_half, sign, PLATE)
    return Mesh.concat([bumper, *lamps, plate])
