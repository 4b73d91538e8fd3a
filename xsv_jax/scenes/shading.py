"""Procedural materials and lighting.

Each material mixes two colours by a pattern made of fractal value noise (several octaves,
from a scale of metres down to centimetres), a checkerboard and stripes at its own
frequencies, and a fine-grain noise. Light is Lambertian: an ambient term, one directional
light and one point light per room (inverse-square-like falloff), without shadows. The colour
of a surface point depends on the point, its normal and the lights only, so images of the same
point from different cameras agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Materials", "Lighting", "draw_materials", "draw_lighting", "albedo", "shade"]

_GRID = 64
_OCTAVES = 4


@dataclass(frozen=True, eq=False)
class Materials:
    """Per-material texture parameters, M materials: ``color_a`` / ``color_b`` [M, 3],
    ``noise_freq`` [M] (cycles per metre of the first octave), ``checker_freq`` [M],
    ``stripe_freq`` [M], ``stripe_angle`` [M] (radians), ``weights`` [M, 3] (noise, checker,
    stripes; sum 1), ``grain`` [M] (fine-noise amplitude), ``offset`` [M, 2], and the shared
    noise lattice ``grid`` [G, G]."""

    color_a: np.ndarray
    color_b: np.ndarray
    noise_freq: np.ndarray
    checker_freq: np.ndarray
    stripe_freq: np.ndarray
    stripe_angle: np.ndarray
    weights: np.ndarray
    grain: np.ndarray
    offset: np.ndarray
    grid: np.ndarray


@dataclass(frozen=True, eq=False)
class Lighting:
    """``ambient`` [3] (RGB), directional light ``direction`` [3] (unit, the way the light
    travels) with ``sun`` [3] (RGB intensity), point lights at ``lamp_pos`` [L, 3] with
    ``lamp_rgb`` [L, 3] and falloff ``lamp_falloff`` [L] (intensity / (1 + falloff * r^2))."""

    ambient: np.ndarray
    direction: np.ndarray
    sun: np.ndarray
    lamp_pos: np.ndarray
    lamp_rgb: np.ndarray
    lamp_falloff: np.ndarray


def draw_materials(rng: np.random.Generator, num: int) -> Materials:
    """Draw ``num`` materials."""
    weights = rng.dirichlet(np.ones(3) * 0.8, size=num)
    return Materials(
        color_a=rng.uniform(0.15, 0.95, size=(num, 3)),
        color_b=rng.uniform(0.05, 0.9, size=(num, 3)),
        noise_freq=np.exp(rng.uniform(np.log(0.4), np.log(3.0), size=num)),
        checker_freq=np.exp(rng.uniform(np.log(0.6), np.log(6.0), size=num)),
        stripe_freq=np.exp(rng.uniform(np.log(2.0), np.log(25.0), size=num)),
        stripe_angle=rng.uniform(0, np.pi, size=num),
        weights=weights,
        grain=rng.uniform(0.05, 0.25, size=num),
        offset=rng.uniform(0, _GRID, size=(num, 2)),
        grid=rng.uniform(0.0, 1.0, size=(_GRID, _GRID)),
    )


def draw_lighting(rng: np.random.Generator, rooms) -> Lighting:
    """Draw the lighting of a layout's ``rooms`` (one lamp under each ceiling, seeded position)."""
    azimuth, elevation = rng.uniform(0, 2 * np.pi), rng.uniform(0.35, 1.3)
    direction = np.array([np.cos(elevation) * np.cos(azimuth), np.sin(elevation), np.cos(elevation) * np.sin(azimuth)])
    tint = rng.uniform(0.8, 1.0, size=3)
    sun = rng.uniform(0.35, 0.75) * tint / tint.max()
    ambient = rng.uniform(0.2, 0.45) * rng.uniform(0.85, 1.0, size=3)
    pos, rgb = [], []
    for room in rooms:
        lo, hi = np.array(room.lo), np.array(room.hi)
        p = lo + (hi - lo) * rng.uniform(0.3, 0.7, size=3)
        p[1] = lo[1] + 0.15
        pos.append(p)
        warm = rng.uniform(0.75, 1.0, size=3)
        rgb.append(rng.uniform(0.3, 1.2) * warm / warm.max())
    return Lighting(ambient, direction, sun, np.array(pos), np.array(rgb), rng.uniform(0.05, 0.3, size=len(rooms)))


def _value_noise(grid: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Periodic smooth value noise of ``grid`` [G, G] at lattice coordinates (a, b) [N] -> [N]."""
    size = grid.shape[0]
    a0, b0 = np.floor(a), np.floor(b)
    fa, fb = a - a0, b - b0
    fa, fb = fa * fa * (3 - 2 * fa), fb * fb * (3 - 2 * fb)
    ia, ib = a0.astype(np.int64) % size, b0.astype(np.int64) % size
    ja, jb = (ia + 1) % size, (ib + 1) % size
    top = grid[ia, ib] * (1 - fb) + grid[ia, jb] * fb
    bottom = grid[ja, ib] * (1 - fb) + grid[ja, jb] * fb
    return top * (1 - fa) + bottom * fa


def _fbm(grid, a, b, octaves: int) -> np.ndarray:
    """Fractal sum of ``octaves`` value-noise octaves (lacunarity 2, gain 0.5), in [0, 1]."""
    total, amp, norm = np.zeros_like(a), 1.0, 0.0
    for o in range(octaves):
        f = 2.0**o
        total += amp * _value_noise(grid, a * f + 17.3 * o, b * f - 9.1 * o)
        norm += amp
        amp *= 0.5
    return total / norm


def albedo(materials: Materials, material: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Surface colour [N, 3] of points with ``material`` [N] at texture coordinates ``uv`` [N, 2]."""
    a, b = uv[:, 0], uv[:, 1]
    m = materials
    off = m.offset[material]
    f = m.noise_freq[material]
    noise = _fbm(m.grid, a * f + off[:, 0], b * f + off[:, 1], _OCTAVES)
    cf = m.checker_freq[material]
    checker = (np.floor(a * cf) + np.floor(b * cf)) % 2
    ang = m.stripe_angle[material]
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * m.stripe_freq[material] * (a * np.cos(ang) + b * np.sin(ang)))
    w = m.weights[material]
    pattern = w[:, 0] * noise + w[:, 1] * checker + w[:, 2] * stripes
    grain = _value_noise(m.grid, a * 40.0 + off[:, 1], b * 40.0 + off[:, 0])
    color = m.color_a[material] * (1 - pattern[:, None]) + m.color_b[material] * pattern[:, None]
    return color * (1 - m.grain[material] * grain)[:, None]


def shade(
    materials: Materials,
    lighting: Lighting,
    points: np.ndarray,
    normal: np.ndarray,
    material: np.ndarray,
    uv: np.ndarray,
) -> np.ndarray:
    """RGB [N, 3] in [0, 1] of surface ``points`` [N, 3] with unit ``normal`` [N, 3]."""
    light = np.broadcast_to(lighting.ambient, points.shape).copy()
    light += np.clip(normal @ -lighting.direction, 0, None)[:, None] * lighting.sun
    for pos, rgb, falloff in zip(lighting.lamp_pos, lighting.lamp_rgb, lighting.lamp_falloff):
        to = pos - points
        r2 = np.sum(to * to, axis=-1)
        cos = np.clip(np.sum(normal * to, axis=-1) / np.sqrt(r2), 0, None)
        light += (cos / (1 + falloff * r2))[:, None] * rgb
    return np.clip(albedo(materials, material, uv) * light, 0.0, 1.0)
