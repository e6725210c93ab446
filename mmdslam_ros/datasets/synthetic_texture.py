"""Procedural, view-consistent surface textures for the synthetic dataset (DESIGN §5).

A texture is a stack of layers evaluated at surface coordinates (s, t) in metres, so a
colour is a function of the 3D hit point and never of the image. Every edge is
anti-aliased analytically with the pixel footprint `fw` (metres per pixel at the hit),
and patterns finer than a few pixels fade to their mean colour, so nothing aliases at
distance: ORB gets corners (bricks, checkers, posters, blobs), EDLines gets straight
edges (frames, stripes, mortar lines).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

# Minimum edge softness (m): keeps near-range edges a pixel or so wide, not stair-stepped.
_MIN_SOFT = 0.002


def _coverage(sd: np.ndarray, fw: np.ndarray) -> np.ndarray:
    """Return the anti-aliased coverage [N] of a shape from its signed distance sd [N]."""
    return np.clip(0.5 - sd / np.maximum(fw, _MIN_SOFT), 0.0, 1.0)


def _fade(period: float, fw: np.ndarray) -> np.ndarray:
    """Return how much of a pattern of `period` (m) survives at footprint fw [N] (1 = all)."""
    return np.clip(period / (4.0 * np.maximum(fw, 1e-6)) - 1.0, 0.0, 1.0)


def _hash(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Hash integer lattice coordinates to floats in [0, 1) (deterministic, vectorised)."""
    # uint32 arithmetic wraps modulo 2^32, which is what the hash wants.
    h = (ix.astype(np.uint32) * np.uint32(374761393) + iy.astype(np.uint32)
         * np.uint32(668265263) + np.uint32((seed * 982451653) & 0xFFFFFFFF))
    h = (h ^ (h >> np.uint32(13))) * np.uint32(1274126177)
    h ^= h >> np.uint32(16)
    return h.astype(np.float64) / 4294967296.0


_TABLE = 256        # lattice period of value noise (cells, a power of 2); >> any room


@functools.lru_cache(maxsize=256)
def _lattice(seed: int) -> np.ndarray:
    """Return the random lattice values [TABLE + 1, TABLE + 1] of one noise seed."""
    i = np.arange(_TABLE + 1) % _TABLE
    ix, iy = np.meshgrid(i, i, indexing='ij')
    table = _hash(ix, iy, seed).astype(np.float32)
    table.flags.writeable = False
    return table


def value_noise(s: np.ndarray, t: np.ndarray, cell: float, seed: int) -> np.ndarray:
    """Return smooth value noise [N] in [0, 1] with lattice spacing `cell` (m)."""
    x, y = s / cell, t / cell
    fx, fy = np.floor(x), np.floor(y)
    # & wraps negatives too (two's complement) and is far cheaper than %.
    ix, iy = fx.astype(np.int64) & (_TABLE - 1), fy.astype(np.int64) & (_TABLE - 1)
    fx, fy = x - fx, y - fy
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    lat = _lattice(seed).ravel()
    idx = ix * (_TABLE + 1) + iy
    a, b = lat.take(idx), lat.take(idx + _TABLE + 1)
    c, d = lat.take(idx + 1), lat.take(idx + _TABLE + 2)
    return (a + (b - a) * fx) * (1 - fy) + (c + (d - c) * fx) * fy


class Layer:
    """One step of a texture: blends its pattern into `rgb` in place."""

    def apply(self, rgb: np.ndarray, s: np.ndarray, t: np.ndarray, fw: np.ndarray) -> None:
        """Blend this layer into rgb [N, 3] (0..1) at surface coords s, t [N], footprint fw."""
        raise NotImplementedError


def _blend(rgb: np.ndarray, color, alpha: np.ndarray) -> None:
    # Most layers touch a small part of a surface: blend only where they cover it.
    nz = np.flatnonzero(alpha)
    if len(nz) == len(alpha):
        rgb += alpha[:, None] * (np.asarray(color, dtype=rgb.dtype)[None] - rgb)
    elif len(nz):
        sub = rgb[nz]
        sub += alpha[nz, None] * (np.asarray(color, dtype=rgb.dtype)[None] - sub)
        rgb[nz] = sub


@dataclass
class Fill(Layer):
    """A flat colour."""

    color: Sequence[float]

    def apply(self, rgb, s, t, fw):
        rgb[:] = np.asarray(self.color, dtype=rgb.dtype)


@dataclass
class Noise(Layer):
    """Multi-octave brightness/tint noise (plaster, wood, carpet)."""

    cell: float                      # coarsest lattice spacing (m)
    amp: float                       # brightness amplitude (0..1)
    seed: int
    octaves: int = 3

    def apply(self, rgb, s, t, fw):
        total = np.zeros_like(s)
        cell, amp = self.cell, self.amp
        fw_min = float(fw.min()) if len(fw) else 1.0
        for k in range(self.octaves):
            if _fade(cell, np.array([fw_min]))[0] <= 0:
                break                  # this octave and finer ones are below a pixel
            n = value_noise(s, t, cell, self.seed + 7919 * k) - 0.5
            total += amp * _fade(cell, fw) * n
            cell, amp = cell / 2.0, amp / 2.0
        rgb += total[:, None]


@dataclass
class Blobs(Layer):
    """Thresholded smooth noise: blob-shaped spots with crisp edges (point-rich)."""

    cell: float                      # blob scale (m)
    threshold: float                 # 0..1; higher = fewer blobs
    color: Sequence[float]
    seed: int

    def apply(self, rgb, s, t, fw):
        n = value_noise(s, t, self.cell, self.seed)
        # The noise changes by about 1.5 per cell, so its signed distance is (thr - n) cell/1.5.
        sd = (self.threshold - n) * self.cell / 1.5
        _blend(rgb, self.color, _coverage(sd, fw) * _fade(self.cell, fw))


@dataclass
class Grid(Layer):
    """Bricks (rows offset by half a brick) or tiles: mortar lines of `thickness`."""

    period_s: float
    period_t: float
    thickness: float
    color: Sequence[float]           # mortar / grout colour
    stagger: bool = True             # brick bond
    jitter: float = 0.0              # per-brick brightness variation
    seed: int = 0

    def apply(self, rgb, s, t, fw):
        row = np.floor(t / self.period_t)
        s_off = s + (0.5 * self.period_s * (row % 2) if self.stagger else 0.0)
        col = np.floor(s_off / self.period_s)
        if self.jitter:
            rgb += (self.jitter * (_hash(col, row, self.seed) - 0.5)
                    * _fade(min(self.period_s, self.period_t), fw))[:, None]
        ds = self.period_s * np.abs(s_off / self.period_s - col - 0.5)
        dt = self.period_t * np.abs(t / self.period_t - row - 0.5)
        d_edge = np.minimum(0.5 * self.period_s - ds, 0.5 * self.period_t - dt)
        mortar = _coverage(d_edge - 0.5 * self.thickness, fw)
        # Far away the lines blur into their area fraction rather than aliasing.
        frac = self.thickness * (self.period_s + self.period_t) / (self.period_s * self.period_t)
        f = _fade(min(self.period_s, self.period_t), fw)
        _blend(rgb, self.color, f * mortar + (1 - f) * min(frac, 1.0))


@dataclass
class Checker(Layer):
    """An anti-aliased checkerboard of two colours, optionally inside a rectangle."""

    size: float
    color_a: Sequence[float]
    color_b: Sequence[float]

    def apply(self, rgb, s, t, fw):
        fwc = np.maximum(fw, _MIN_SOFT)

        def wave(x):
            tri = 1.0 - 2.0 * np.abs(np.mod(x / self.size, 2.0) - 1.0)
            return np.clip(tri * 0.5 * self.size / fwc, -1.0, 1.0)

        a = 0.5 + 0.5 * wave(s) * wave(t) * _fade(self.size, fw)
        ca = np.asarray(self.color_a, dtype=rgb.dtype)
        cb = np.asarray(self.color_b, dtype=rgb.dtype)
        rgb[:] = a[:, None] * ca + (1 - a[:, None]) * cb


@dataclass
class Band(Layer):
    """A straight painted stripe across the surface at constant t (or s if `along_s`)."""

    lo: float
    hi: float
    color: Sequence[float]
    along_s: bool = False            # True: a vertical stripe lo <= s <= hi

    def apply(self, rgb, s, t, fw):
        x = s if self.along_s else t
        sd = np.abs(x - 0.5 * (self.lo + self.hi)) - 0.5 * (self.hi - self.lo)
        _blend(rgb, self.color, _coverage(sd, fw))


@dataclass
class Rect(Layer):
    """A rectangle [s0, s1] x [t0, t1] filled with inner layers and an optional frame.

    Posters, doors and windows: inner layers see coordinates relative to (s0, t0).
    """

    s0: float
    t0: float
    s1: float
    t1: float
    inner: list = field(default_factory=list)
    frame: float = 0.0               # frame width (m); 0 = none
    frame_color: Sequence[float] = (0.1, 0.1, 0.1)

    def _sd(self, s, t):
        cs, ct = 0.5 * (self.s0 + self.s1), 0.5 * (self.t0 + self.t1)
        hs, ht = 0.5 * (self.s1 - self.s0), 0.5 * (self.t1 - self.t0)
        return np.maximum(np.abs(s - cs) - hs, np.abs(t - ct) - ht)

    def apply(self, rgb, s, t, fw):
        sd = self._sd(s, t)
        alpha = _coverage(sd, fw)
        inside = alpha > 0
        if self.inner and inside.any():
            sub = rgb[inside].copy()
            si, ti, fi = s[inside] - self.s0, t[inside] - self.t0, fw[inside]
            for layer in self.inner:
                layer.apply(sub, si, ti, fi)
            a = alpha[inside][:, None]
            rgb[inside] = a * sub + (1 - a) * rgb[inside]
        if self.frame > 0:
            _blend(rgb, self.frame_color, _coverage(np.abs(sd) - 0.5 * self.frame, fw))

    def outline(self) -> np.ndarray:
        """Return the four edges [4, 2, 2] of the rectangle in (s, t)."""
        c = np.array([[self.s0, self.t0], [self.s1, self.t0], [self.s1, self.t1],
                      [self.s0, self.t1]])
        return np.stack([c, np.roll(c, -1, axis=0)], axis=1)


@dataclass
class Texture:
    """A stack of layers; the colour of a surface point is a function of (s, t) only."""

    layers: list

    def color(self, s: np.ndarray, t: np.ndarray, fw: np.ndarray) -> np.ndarray:
        """Return colours [N, 3] in 0..1 at surface coords s, t [N] with footprint fw [N]."""
        rgb = np.full((s.shape[0], 3), 0.5, dtype=s.dtype)
        for layer in self.layers:
            layer.apply(rgb, s, t, fw)
        return np.clip(rgb, 0.0, 1.0)

    def rects(self) -> list:
        """Return the top-level rectangles (doors, windows, posters, panels) of this texture."""
        return [layer for layer in self.layers if isinstance(layer, Rect)]

    def bands(self) -> list:
        """Return the top-level painted stripes (and baseboards) of this texture."""
        return [layer for layer in self.layers if isinstance(layer, Band)]
