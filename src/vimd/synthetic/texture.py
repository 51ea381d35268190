"""Procedural solid textures: two colours mixed by a sharp-cornered pattern (checker, tiles,
stripes, noise blotches), modulated by fractal value noise.

*Solid* textures are functions of the world point, so a surface point looks the same from every
view: this is what makes the rendered sequences photometrically consistent for multi-view
warping. The sharp corners and the noise leave no surface flat-coloured, so corner detectors
find features everywhere. :mod:`vimd.synthetic.raycast` compiles the same arithmetic.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def _hash3(ix: np.ndarray, iy: np.ndarray, iz: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) on the integer lattice (vectorised)."""
    # Integer mixing (a cheap PCG-like hash): wrap-around arithmetic in uint32 is intended.
    h = (
        ix.astype(np.uint32) * np.uint32(73856093)
        ^ iy.astype(np.uint32) * np.uint32(19349663)
        ^ iz.astype(np.uint32) * np.uint32(83492791)
        ^ np.uint32((seed * 2654435761) & 0xFFFFFFFF)
    )
    h ^= h >> np.uint32(13)
    h *= np.uint32(1274126177)
    h ^= h >> np.uint32(16)
    return (h & np.uint32(0xFFFFFF)).astype(np.float64) / float(0x1000000)


def value_noise(points: np.ndarray, scale: float, seed: int, octaves: int = 3) -> np.ndarray:
    """Fractal 3-D value noise in [0, 1].

    Args:
        points: ``(N, 3)`` world points.
        scale: size in metres of the coarsest lattice cell.
        seed: lattice seed.
        octaves: number of octaves (each half the cell size, half the amplitude).

    Returns:
        ``(N,)`` noise values, smooth in space.
    """
    total = np.zeros(points.shape[0])
    amp, norm = 1.0, 0.0
    with np.errstate(over="ignore"):
        for octave in range(octaves):
            p = points / (scale / 2**octave)
            i0 = np.floor(p)
            f = p - i0
            f = f * f * (3.0 - 2.0 * f)  # smoothstep: continuous derivative across cells
            i0 = i0.astype(np.int64)
            acc = np.zeros(points.shape[0])
            for dx in (0, 1):
                wx = f[:, 0] if dx else 1.0 - f[:, 0]
                for dy in (0, 1):
                    wy = f[:, 1] if dy else 1.0 - f[:, 1]
                    for dz in (0, 1):
                        wz = f[:, 2] if dz else 1.0 - f[:, 2]
                        acc += (
                            wx
                            * wy
                            * wz
                            * _hash3(
                                i0[:, 0] + dx, i0[:, 1] + dy, i0[:, 2] + dz, seed + 7919 * octave
                            )
                        )
            total += amp * acc
            norm += amp
            amp *= 0.5
    return total / norm


@dataclass
class Texture:
    """A solid texture: two colours mixed by a sharp pattern, modulated by value noise.

    Attributes:
        color_a, color_b: ``(3,)`` RGB in [0, 1].
        pattern: ``"checker"`` (3-D checkerboard), ``"tiles"`` (checker with dark grout lines),
            ``"stripes"`` (plaid of bands along ``direction`` and a second direction) or
            ``"noise"`` (thresholded blotches).
        cell: pattern period in metres.
        noise_scale: coarsest value-noise cell in metres.
        noise_amount: how strongly the noise darkens/brightens (0 = none).
        direction: ``(3,)`` stripe direction.
        offset: ``(3,)`` shifts the pattern so that neighbouring objects do not line up.
        seed: noise seed.
    """

    color_a: np.ndarray
    color_b: np.ndarray
    pattern: str = "checker"
    cell: float = 0.25
    noise_scale: float = 0.3
    noise_amount: float = 0.35
    direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    seed: int = 0

    PATTERNS = ("checker", "tiles", "stripes", "noise")

    def __post_init__(self) -> None:
        if self.pattern not in self.PATTERNS:
            raise ValueError(f"Texture.pattern={self.pattern!r}; expected one of {self.PATTERNS}")
        if self.cell <= 0:
            raise ValueError(f"Texture.cell must be > 0, got {self.cell}")

    def __call__(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Albedo ``(N, 3)`` in [0, 1] at world points ``(N, 3)``.

        ``normals (N, 3)`` (optional) let the ``tiles`` pattern draw grout lines only along the
        surface's own directions.
        """
        p = points + self.offset
        # Tiny bias keeps points lying exactly on a cell boundary (axis-aligned walls at
        # integer multiples of the cell) from flickering between the two colours.
        q = np.floor(p / self.cell + 1e-4).astype(np.int64)
        if self.pattern == "checker":
            m = ((q[:, 0] + q[:, 1] + q[:, 2]) & 1).astype(np.float64)
        elif self.pattern == "tiles":
            m = ((q[:, 0] + q[:, 1] + q[:, 2]) & 1).astype(np.float64) * 0.6 + 0.2
            frac = p / self.cell - np.floor(p / self.cell)
            # Grout: near a cell border along a direction that runs along the surface. The
            # axis most aligned with the normal crosses the surface, so it is ignored; without
            # normals only crossings of two borders are marked.
            near = np.minimum(frac, 1.0 - frac) < 0.04
            if normals is not None:
                across = np.argmax(np.abs(normals), axis=1)
                near[np.arange(len(near)), across] = False
                grout = near.any(axis=1)
            else:
                grout = near.sum(axis=1) >= 2
            m = np.where(grout, -0.6, m)
        elif self.pattern == "stripes":
            # Two crossing band families (plaid): single bands would have no corners.
            d1 = self.direction / np.linalg.norm(self.direction)
            d2 = np.cross(d1, np.array([0.3, 0.5, 0.8]))
            d2 /= np.linalg.norm(d2) + 1e-12
            s1 = np.floor(p @ d1 / self.cell)
            s2 = np.floor(p @ d2 / (1.7 * self.cell))
            m = ((s1 + s2) % 2).astype(np.float64)
        else:  # noise blotches with sharp contours
            m = (value_noise(p, self.cell * 2.0, self.seed + 101, octaves=2) > 0.5).astype(
                np.float64
            )
        m = m[:, None]
        base = self.color_a[None] * (1.0 - m) + self.color_b[None] * m
        base = np.where(m < 0, self.color_a[None] * 0.25, base)
        n = value_noise(p, self.noise_scale, self.seed, octaves=2)
        mod = 1.0 + self.noise_amount * (2.0 * n - 1.0)
        return np.clip(base * mod[:, None], 0.0, 1.0)
