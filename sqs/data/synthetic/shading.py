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
SKY_HORIZON = np.array([0.80, 0.86, 0.93], dtype=np.float32)
SKY_ZENITH = np.array([0.30, 0.50, 0.86], dtype=np.float32)
HAZE = np.array([0.74, 0.79, 0.85], dtype=np.float32)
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
    """A deterministic pseudo-random float32 in [0, 1) per integer cell: (3, ...) int32 -> (...).

    Integer arithmetic wraps around on purpose (it is a hash).
    """
    mix = (salt * 2654435761) & 0x7FFFFFFF
    h = cells[0] * 73856093 ^ cells[1] * 19349663 ^ cells[2] * 83492791 ^ mix
    h = (h ^ (h >> 13)) * 1274126177
    h ^= h >> 16
    return (h & 0xFFFFFF).astype(np.float32) * np.float32(1.0 / 0x1000000)


def _cells(p: np.ndarray, size: float) -> np.ndarray:
    return np.floor(p * np.float32(1.0 / size)).astype(np.int32)


def _grain(p: np.ndarray, salt: int, amount: float) -> np.ndarray:
    """Fine multiplicative grain (centimetre cells) so every surface has texture to match: (3, m) -> (m,)."""
    return np.float32(1.0 - 0.5 * amount) + np.float32(amount) * hash01(_cells(p, 0.04), salt + 7)


def _rgb(*v) -> np.ndarray:
    """A colour as a (3, 1) float32 column, to broadcast over (3, m) pixels."""
    return np.array(v, dtype=np.float32).reshape(3, 1)


def albedo(material: Material, local: np.ndarray) -> np.ndarray:
    """(3, m) float32 albedo of a material at (3, m) float32 points in its shape's frame (metres)."""
    s = material.scale
    if material.pattern == "stripes":
        mix = (_cells(local[2], s) & 1).astype(np.float32)
    elif material.pattern == "checker":
        c = _cells(local, s)
        mix = ((c[0] + c[1] + c[2]) & 1).astype(np.float32)
    elif material.pattern == "noise":
        mix = hash01(_cells(local, s), material.salt)
    elif material.pattern == "windows":
        # A facade: window panes on a grid along both horizontal axes (whichever face is hit) and in height.
        along = np.mod((local[0] + local[1]) * np.float32(1 / s), np.float32(1.0))
        up = np.mod(local[2] * np.float32(1 / (1.1 * s)), np.float32(1.0))
        mix = ((along > 0.3) & (along < 0.75) & (up > 0.35) & (up < 0.8)).astype(np.float32)
    else:
        raise ValueError(f"material pattern {material.pattern!r} is not one of {PATTERNS}")
    a, b = _rgb(*material.colour_a), _rgb(*material.colour_b)
    return (a + mix * (b - a)) * _grain(local, material.salt, 0.16)


def ground_albedo(road: roads.Road, points: np.ndarray, salt: int) -> tuple[np.ndarray, np.ndarray]:
    """The ground at (3, m) float32 global points: (3, m) float32 albedo and (m,) LiDAR reflectivity.

    Asphalt with painted markings, a concrete shoulder, paved sidewalk tiles and grass, by the road's cross-section.
    (float32 global coordinates resolve 0.1 mm at a kilometre, plenty for texture.)
    """
    s, d = road.to_road(points[0], points[1])
    label = road.section.ground_label(d)
    blotch = hash01(_cells(points, 0.6), salt)
    colour = np.empty((3, points.shape[1]), dtype=np.float32)
    refl = np.empty(points.shape[1], dtype=np.float32)

    asphalt = label == roads.LABELS["driveable_surface"]
    colour[:, asphalt] = (0.25 + 0.07 * blotch[asphalt]) * _rgb(1.0, 1.0, 1.03)
    refl[asphalt] = 8.0
    white, yellow = road.section.paint(s, d)
    colour[:, white & asphalt] = _rgb(0.86, 0.86, 0.84)
    colour[:, yellow & asphalt] = _rgb(0.86, 0.70, 0.22)
    refl[(white | yellow) & asphalt] = 90.0

    shoulder = label == roads.LABELS["other_flat"]
    colour[:, shoulder] = (0.42 + 0.08 * blotch[shoulder]) * _rgb(1.0, 0.97, 0.9)
    refl[shoulder] = 22.0

    walk = label == roads.LABELS["sidewalk"]
    sd = np.stack([s[walk], d[walk], np.zeros_like(s[walk])])
    tile = hash01(_cells(sd, 0.6), salt + 1)
    joint = (np.mod(sd[0], np.float32(0.6)) < 0.03) | (np.mod(sd[1], np.float32(0.6)) < 0.03)
    colour[:, walk] = np.where(joint, np.float32(0.38), 0.55 + 0.12 * tile) * _rgb(1.0, 0.96, 0.9)
    refl[walk] = 30.0

    grass = label == roads.LABELS["terrain"]
    colour[:, grass] = _rgb(0.20, 0.36, 0.12) + blotch[grass] * _rgb(0.16, -0.03, 0.06)
    refl[grass] = 14.0
    return colour * _grain(points, salt, 0.2), refl


def sky(dirs: np.ndarray) -> np.ndarray:
    """(3, m) float32 sky colour along global directions (3, m): pale at the horizon, blue at the zenith."""
    up = np.clip(dirs[2] / np.sqrt(dirs[0] ** 2 + dirs[1] ** 2 + dirs[2] ** 2), 0.0, 1.0)
    horizon, zenith = SKY_HORIZON.reshape(3, 1), SKY_ZENITH.reshape(3, 1)
    return horizon + np.sqrt(up) * (zenith - horizon)


def camera_pixels(albedo_rgb: np.ndarray, normals: np.ndarray, distance: np.ndarray, dirs: np.ndarray,
                  sun: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 RGB: Lambertian albedo x (ambient + diffuse max(0, n . sun)) faded into haze with `distance`
    (N,) metres; sky where distance is inf. `albedo_rgb`, `normals`, `dirs` (3, N) float32, global frame."""
    light = normals[0] * np.float32(sun[0])
    light += normals[1] * np.float32(sun[1])
    light += normals[2] * np.float32(sun[2])
    np.clip(light, 0.0, None, out=light)
    light *= np.float32(255.0 * DIFFUSE)
    light += np.float32(255.0 * AMBIENT)
    fade = np.exp(distance * np.float32(-1.0 / HAZE_DISTANCE))  # 0 for the sky's infinite distance
    light *= fade
    haze = np.float32(1.0) - fade
    sky_px = ~np.isfinite(distance)
    sky_rgb = np.float32(255.0) * sky(dirs[:, sky_px])
    channels = []
    for c in range(3):
        value = albedo_rgb[c] * light
        value += haze * np.float32(255.0 * HAZE[c])
        value[sky_px] = sky_rgb[c]
        value += np.float32(0.5)
        np.clip(value, 0.0, 255.0, out=value)
        channels.append(value.astype(np.uint8))
    return np.stack(channels, axis=-1)


def lidar_intensity(reflectivity: np.ndarray, normals: np.ndarray, unit_dirs: np.ndarray) -> np.ndarray:
    """(m,) intensity in 0..255: reflectivity (m,), dimmer at grazing incidence; normals, unit_dirs (3, m)."""
    cos = np.abs(normals[0] * unit_dirs[0] + normals[1] * unit_dirs[1] + normals[2] * unit_dirs[2])
    return np.clip(reflectivity * (0.35 + 0.65 * cos), 0.0, 255.0)
