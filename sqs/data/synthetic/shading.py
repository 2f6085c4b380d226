"""Appearance: solid textures, the road surface, Lambertian shading under a sun, sky and haze; LiDAR intensity.

Textures are functions of a point's coordinates in its shape's own frame (or the road's), so a surface point has the
same colour from every camera and every timestamp: what photometric reconstruction needs. Colours are linear RGB in
[0, 1].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sqs.data.synthetic import road as roads

AMBIENT, DIFFUSE = 0.45, 0.70
SKY_HORIZON = np.array([0.80, 0.86, 0.93])
SKY_ZENITH = np.array([0.30, 0.50, 0.86])
HAZE = np.array([0.74, 0.79, 0.85])
HAZE_DISTANCE = 350.0  # metres; the visibility of the haze

PATTERNS = ("stripes", "checker", "noise", "windows")


@dataclass(frozen=True)
class Material:
    """How a shape looks and what it is.

    `label`: SurroundOcc class (1..16). `colour_a`, `colour_b`: the two RGB albedos its pattern mixes. `pattern`: one
    of PATTERNS, at cell size `scale` metres. `reflectivity`: LiDAR intensity (0..255) at normal incidence.
    `salt`: seeds the material's noise, so two objects of the same kind differ.
    """

    label: int
    colour_a: tuple[float, float, float]
    colour_b: tuple[float, float, float]
    pattern: str
    scale: float
    reflectivity: float
    salt: int


def hash01(cells: np.ndarray, salt: int) -> np.ndarray:
    """A deterministic pseudo-random value in [0, 1) per integer cell: (..., 3) int64 -> (...)."""
    h = cells[..., 0] * 73856093 ^ cells[..., 1] * 19349663 ^ cells[..., 2] * 83492791 ^ (salt * 2654435761)
    h = (h ^ (h >> 13)) * 1274126177
    h = h ^ (h >> 16)
    return (h & 0xFFFFFF) / float(0x1000000)


def _cells(p: np.ndarray, size: float) -> np.ndarray:
    return np.floor(p / size).astype(np.int64)


def _grain(p: np.ndarray, salt: int, amount: float) -> np.ndarray:
    """Fine multiplicative grain (centimetre cells) so every surface has texture to match."""
    return 1.0 + amount * (hash01(_cells(p, 0.04), salt + 7) - 0.5)


def albedo(material: Material, local: np.ndarray) -> np.ndarray:
    """(m, 3) albedo of a material at (m, 3) points in its shape's frame (metres)."""
    s = material.scale
    if material.pattern == "stripes":
        mix = np.floor(local[:, 2] / s) % 2
    elif material.pattern == "checker":
        mix = _cells(local, s).sum(axis=1) % 2
    elif material.pattern == "noise":
        mix = hash01(_cells(local, s), material.salt)
    elif material.pattern == "windows":
        # A facade: window panes on a grid along both horizontal axes (whichever face is hit) and in height.
        along = np.mod((local[:, 0] + local[:, 1]) / s, 1.0)
        up = np.mod(local[:, 2] / (1.1 * s), 1.0)
        mix = ((along > 0.3) & (along < 0.75) & (up > 0.35) & (up < 0.8)).astype(np.float64)
    else:
        raise ValueError(f"material pattern {material.pattern!r} is not one of {PATTERNS}")
    a, b = np.asarray(material.colour_a), np.asarray(material.colour_b)
    colour = a + mix[:, None] * (b - a)
    return colour * _grain(local, material.salt, 0.16)[:, None]


def ground_albedo(road: roads.Road, points: np.ndarray, salt: int) -> tuple[np.ndarray, np.ndarray]:
    """The ground at (m, 3) global points: (m, 3) albedo and (m,) LiDAR reflectivity.

    Asphalt with painted markings, a concrete shoulder, paved sidewalk tiles and grass, by the road's cross-section.
    """
    s, d = road.to_road(points[:, :2])
    label = roads.ground_label(d)
    sd = np.stack([s, d, np.zeros_like(s)], axis=1)
    blotch = hash01(_cells(points, 0.6), salt)
    colour = np.empty((len(points), 3))
    refl = np.empty(len(points))

    asphalt = label == roads.LABELS["driveable_surface"]
    colour[asphalt] = (0.25 + 0.07 * blotch[asphalt])[:, None] * np.array([1.0, 1.0, 1.03])
    refl[asphalt] = 8.0
    white, yellow = roads.paint(s, d)
    colour[white & asphalt] = (0.86, 0.86, 0.84)
    colour[yellow & asphalt] = (0.86, 0.70, 0.22)
    refl[(white | yellow) & asphalt] = 90.0

    shoulder = label == roads.LABELS["other_flat"]
    colour[shoulder] = (0.42 + 0.08 * blotch[shoulder])[:, None] * np.array([1.0, 0.97, 0.9])
    refl[shoulder] = 22.0

    walk = label == roads.LABELS["sidewalk"]
    tile = hash01(_cells(sd[walk], 0.6), salt + 1)
    joint = (np.mod(sd[walk, :2], 0.6) < 0.03).any(axis=1)
    tone = np.where(joint, 0.38, 0.55 + 0.12 * tile)
    colour[walk] = tone[:, None] * np.array([1.0, 0.96, 0.9])
    refl[walk] = 30.0

    grass = label == roads.LABELS["terrain"]
    mix = hash01(_cells(points[grass], 0.8), salt + 2)[:, None]
    colour[grass] = np.array([0.20, 0.36, 0.12]) + mix * np.array([0.16, -0.03, 0.06])
    refl[grass] = 14.0
    return colour * _grain(points, salt, 0.2)[:, None], refl


def sky(dirs: np.ndarray) -> np.ndarray:
    """(..., 3) sky colour along global directions (..., 3): pale at the horizon, blue at the zenith."""
    up = np.clip(dirs[..., 2] / np.linalg.norm(dirs, axis=-1), 0.0, 1.0)
    w = np.sqrt(up)[..., None]
    return SKY_HORIZON + w * (SKY_ZENITH - SKY_HORIZON)


def lambert(albedo_rgb: np.ndarray, normals: np.ndarray, sun: np.ndarray, distance: np.ndarray) -> np.ndarray:
    """(m, 3) shaded colour: albedo x (ambient + diffuse max(0, n . sun)), faded into haze with `distance` (m,)."""
    light = AMBIENT + DIFFUSE * np.clip(normals @ sun, 0.0, None)
    fade = np.exp(-distance / HAZE_DISTANCE)[:, None]
    return fade * albedo_rgb * light[:, None] + (1 - fade) * HAZE


def lidar_intensity(reflectivity: np.ndarray, normals: np.ndarray, unit_dirs: np.ndarray) -> np.ndarray:
    """(m,) intensity in 0..255: reflectivity, dimmer at grazing incidence."""
    cos = np.abs((normals * unit_dirs).sum(axis=1))
    return np.clip(reflectivity * (0.35 + 0.65 * cos), 0.0, 255.0)
