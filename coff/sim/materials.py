"""Surface materials at the LiDAR's wavelength (905 nm): what a ray does when it meets a triangle.

Every triangle of the scene carries one material code (an index into ``MATERIALS``).  The values
are diffuse reflectivities at 905 nm from published measurements (docs/simulator.md lists each
source): asphalt ~0.1, concrete ~0.3, vegetation 0.4-0.6 (leaves are bright in the near infrared),
car paint 0.05 (black) to 0.7 (white), tyres ~0.03.  Retro-reflective surfaces (licence plates,
lamps, road signs, lane paint with glass beads) send the beam back to the sensor whatever the
incidence.  Glass lets most rays through (``transmit``) and, being specular, returns little of the
rest (``drop``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    """How one kind of surface answers a 905 nm pulse."""

    name: str
    reflectivity: float  # diffuse (Lambertian) albedo in [0, 1]
    retro: bool = False  # retro-reflective: the return does not fall with the incidence angle
    transmit: float = 0.0  # probability that a ray passes through and goes on (glass)
    drop: float = 0.0  # extra probability that a ray that stops here returns nothing (specular)


MATERIALS = (
    Material("asphalt", 0.10),
    Material("lane_paint", 0.45, retro=True),
    Material("concrete", 0.30),  # walkways, kerbs, walls
    Material("grass", 0.45),
    Material("paint_black", 0.05, drop=0.35),  # dark metallic paint: specular, many rays lost
    Material("paint_grey", 0.25, drop=0.10),
    Material("paint_white", 0.70, drop=0.05),
    Material("glass", 0.05, transmit=0.75, drop=0.80),
    Material("tyre", 0.03, drop=0.20),
    Material("rim", 0.40),
    Material("plate", 0.90, retro=True),
    Material("lamp", 0.60, retro=True),
    Material("plastic", 0.08, drop=0.10),  # bumpers, trim, mirrors' housings
    Material("interior", 0.12),  # seats and dashboard seen through the glass
    Material("facade", 0.30),
    Material("window", 0.05, transmit=0.60, drop=0.85),  # building glass
    Material("metal", 0.35, drop=0.10),  # fences, railings, bicycle frames
    Material("wire_mesh", 0.30, transmit=0.65),  # chain-link fence: most rays pass between the wires
    Material("pole", 0.50),
    Material("sign", 0.90, retro=True),
    Material("foliage", 0.50),
    Material("bark", 0.25),
    Material("clothing", 0.30),
    Material("skin", 0.40),
)
MATERIAL = {m.name: i for i, m in enumerate(MATERIALS)}
REFLECTIVITY = np.array([m.reflectivity for m in MATERIALS])
RETRO = np.array([m.retro for m in MATERIALS])
TRANSMIT = np.array([m.transmit for m in MATERIALS])
DROP = np.array([m.drop for m in MATERIALS])
PAINTS = ("paint_black", "paint_grey", "paint_white")


def material_code(name: str) -> int:
    """The code of a material by name (a clear error for a typo)."""
    if name not in MATERIAL:
        raise ValueError(f"unknown material {name!r}; known: {', '.join(MATERIAL)}")
    return MATERIAL[name]


# The codes the mesh builders use, named once (data read from files goes through material_code).
GLASS, TYRE, RIM, PLATE, LAMP, PLASTIC, INTERIOR = (MATERIAL[n] for n in (
    "glass", "tyre", "rim", "plate", "lamp", "plastic", "interior"))
FOLIAGE, BARK, POLE, SIGN, METAL, CONCRETE, CLOTHING, SKIN = (MATERIAL[n] for n in (
    "foliage", "bark", "pole", "sign", "metal", "concrete", "clothing", "skin"))
