#!/usr/bin/env python3
"""Render btfrig sessions with Mitsuba 3, a renderer btfrig did not write.

Each object is rendered as a complete session in btfrig's format (docs/session-format.md):
session.json with the camera projection, the rig, the calibration in force, the plan and the
frames (their light_rig / light_object COMMANDED under the calibration in force), frames/NNNN.png
(8-bit), mask.png, range.npy (float32 distances along each pixel's ray with range-finder noise)
and truth/ (truth.json and .npy arrays, the layout `btfrig synth` writes).

What the renderer adds that btfrig's own forward model leaves out: point lamps with
inverse-square fall-off, cast shadows, microfacet BSDFs with Fresnel (roughplastic,
roughconductor, a blend of the two), one bounce of inter-reflection, anti-aliased silhouettes
(a box filter over each pixel's footprint) and Monte Carlo noise. Then Gaussian noise of
sigma = 2 and 8-bit quantisation, as `btfrig synth` does.

The lamps are placed by the rig geometry of config/default.toml and a TRUE calibration that is
the seeded offset of `btfrig synth --calibration-error paper` (the same algorithm and keys, so
the same seed gives the same true calibration); the range map gets `--range-noise paper`'s
error (same algorithm and keys). The plan is the default config's (heights, angles, skipped
positions, serpentine order).

Reproducible: fixed seeds, fixed samples per pixel, the Mitsuba version pinned below, the
`scalar_rgb` variant (deterministic whatever the thread count). `--verify DIR` re-renders and
compares every file's bytes with DIR. See docs/renders.md and tests/data/README.md.

Usage:  python3 tools/render_mitsuba.py --out tests/data            # all objects
        python3 tools/render_mitsuba.py --out /tmp/r --objects tile
        python3 tools/render_mitsuba.py --verify tests/data         # bit-identical check
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import struct
import sys
import tempfile
import time
import tomllib
import zlib
from pathlib import Path

import numpy as np

MITSUBA_VERSION = "3.9.1"
VARIANT = "scalar_rgb"
REPO = Path(__file__).resolve().parent.parent

# Image and noise, as `btfrig synth` (src/synth/render.rs, scene.rs).
WIDTH, HEIGHT = 256, 192
FOCAL_PX = 780.0  # the synth small camera (520 px) zoomed 1.5x: objects on ~13-20k pixels
NOISE_SIGMA = 2.0
FULL_SCALE = 255.0
SATURATION = 255
EXPOSURE_S = 1.0
SPP = 16  # samples per pixel
SAMPLER = "stratified"  # a jittered 4x4 grid per pixel
MAX_DEPTH = 3  # camera ray, direct light, one bounce of inter-reflection
NOISE_EVERY = 10  # frames 0, 10, 20, ... are rendered twice to measure the noise level

# The lamps' radiant intensity is eta_h * pi * FALLOFF_REFERENCE_MM^2 (W/sr in render units), so
# a white Lambertian surface facing a lamp FALLOFF_REFERENCE_MM away has pixel value 255 * eta_h.
FALLOFF_REFERENCE_MM = 600.0

# The model's usability rule (src/model/shading.rs) for the truth's counts.
COS_BETA_MIN = 0.05
COS_GAMMA_MIN = 0.1

# `--calibration-error paper` and `--range-noise paper` (src/synth/scene.rs, range.rs).
PAPER_SCALE = 1.01
PAPER_ROTATION_DEG = 1.5
PAPER_TRANSLATION_MM = 20.0
PAPER_ETA_SPREAD = 0.1
SMOOTH_RMS_MM = 0.7
WHITE_SIGMA_MM = 0.3
WAVES = 6

# Domain tags of src/synth/noise.rs, plus one for the renderer's own seeds.
DOMAIN_FRAME = 0x4652_414D_4500_0001
DOMAIN_TEXTURE = 0x5445_5854_5552_0002
DOMAIN_CALIBRATION = 0x4341_4C49_4200_0004
DOMAIN_RANGE = 0x5241_4E47_4500_0005
DOMAIN_MITSUBA = 0x4D49_5453_5542_0006

M64 = (1 << 64) - 1

# Glaze colours (linear RGB albedo), as src/synth/textures.rs.
PALETTE = [
    [0.70, 0.45, 0.25],
    [0.25, 0.35, 0.62],
    [0.76, 0.72, 0.60],
    [0.45, 0.16, 0.12],
    [0.18, 0.46, 0.30],
]


# ---------------------------------------------------------------------------------------------
# Counter-based random numbers: the SplitMix64 of src/synth/noise.rs, bit for bit.


def mix(z: int) -> int:
    z = ((z ^ (z >> 30)) * 0xBF58_476D_1CE4_E5B9) & M64
    z = ((z ^ (z >> 27)) * 0x94D0_49BB_1331_11EB) & M64
    return z ^ (z >> 31)


def key(parts) -> int:
    acc = 0x6A09_E667_F3BC_C909
    for p in parts:
        acc = mix(acc ^ mix((p + 0x9E37_79B9_7F4A_7C15) & M64))
    return acc


def millidegrees(angle_deg: float) -> int:
    return int(round(angle_deg * 1000.0))


class Stream:
    def __init__(self, k: int):
        self.s = k & M64

    def next_u64(self) -> int:
        self.s = (self.s + 0x9E37_79B9_7F4A_7C15) & M64
        return mix(self.s)

    def unit(self) -> float:
        return (self.next_u64() >> 11) / float(1 << 53)

    def uniform(self, lo: float, hi: float) -> float:
        return lo + (hi - lo) * self.unit()

    def gaussian(self) -> float:
        u1 = ((self.next_u64() >> 11) + 1) / float(1 << 53)
        u2 = self.unit()
        return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)

    def unit_vector(self) -> np.ndarray:
        while True:
            v = np.array([self.uniform(-1, 1), self.uniform(-1, 1), self.uniform(-1, 1)])
            n = math.sqrt(float(v @ v))
            if 1e-3 < n <= 1.0:
                return v / n


def _mix_np(z: np.ndarray) -> np.ndarray:
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58_476D_1CE4_E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D0_49BB_1331_11EB)
    return z ^ (z >> np.uint64(31))


def pixel_gaussians(noise_key: int, n_pixels: int) -> np.ndarray:
    """Three standard normals per pixel, `[n, 3]`: the per-pixel streams of
    src/synth/render.rs (`Stream::new(mix(key ^ i * C))`, a Box-Muller pair, then one more)."""
    with np.errstate(over="ignore"):
        i = np.arange(n_pixels, dtype=np.uint64)
        s = _mix_np(np.uint64(noise_key) ^ (i * np.uint64(0xD6E8_FEB8_6659_FD93)))
        golden = np.uint64(0x9E37_79B9_7F4A_7C15)
        draws = []
        for _ in range(4):
            s = s + golden
            draws.append(_mix_np(s))
    scale = 1.0 / float(1 << 53)
    out = np.empty((n_pixels, 3))
    for c, (a, b) in enumerate([(draws[0], draws[1]), (draws[2], draws[3])]):
        u1 = ((a >> np.uint64(11)) + np.uint64(1)).astype(np.float64) * scale
        u2 = (b >> np.uint64(11)).astype(np.float64) * scale
        r = np.sqrt(-2.0 * np.log(u1))
        out[:, 2 * c] = r * np.cos(2.0 * np.pi * u2)
        if c == 0:
            out[:, 1] = r * np.sin(2.0 * np.pi * u2)
    return out


# ---------------------------------------------------------------------------------------------
# Rig, calibration, plan (src/rig/plan.rs, src/geometry/calibration.rs, src/synth/scene.rs).


def scale_rotation(q) -> np.ndarray:
    a, b, c, d = q
    return np.array(
        [
            [a * a + b * b - c * c - d * d, 2 * (b * c - a * d), 2 * (b * d + a * c)],
            [2 * (b * c + a * d), a * a - b * b + c * c - d * d, 2 * (c * d - a * b)],
            [2 * (b * d - a * c), 2 * (c * d + a * b), a * a - b * b - c * c + d * d],
        ]
    )


def apply_calibration(cal: dict, l_rig) -> np.ndarray:
    return scale_rotation(cal["q"]) @ np.asarray(l_rig, float) + np.asarray(cal["t"], float)


def quaternion_product(a, b):
    a0, a1, a2, a3 = a
    b0, b1, b2, b3 = b
    return [
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    ]


def paper_calibration(seed: int, in_force: dict) -> dict:
    """`offset_calibration(seed, in_force, &PAPER_OFFSET)` of src/synth/scene.rs."""
    s = Stream(key([seed, DOMAIN_CALIBRATION]))
    axis = s.unit_vector()
    half = math.radians(PAPER_ROTATION_DEG) / 2.0
    norm = math.sqrt(PAPER_SCALE)
    qe = [norm * math.cos(half)] + [norm * math.sin(half) * float(x) for x in axis]
    te = s.unit_vector() * PAPER_TRANSLATION_MM
    offset = {"q": qe, "t": list(map(float, te))}
    eta = [e * (1.0 + s.uniform(-PAPER_ETA_SPREAD, PAPER_ETA_SPREAD)) for e in in_force["eta"]]
    return {
        "q": quaternion_product(qe, in_force["q"]),
        "t": list(map(float, apply_calibration(offset, in_force["t"]))),
        "eta": eta,
    }


def lamp_position(geometry: dict, z: float, angle_deg: float) -> np.ndarray:
    a = math.radians(angle_deg)
    ax = geometry["axis_mm"]
    r = geometry["radius_mm"]
    return np.array([ax[0] + r * math.cos(a), ax[1] + r * math.sin(a), z])


def occludes(eye, centre, radius, bulb, bulb_radius) -> bool:
    to_object = centre - eye
    dist = float(np.linalg.norm(to_object))
    axis = to_object / dist
    alpha = math.asin(max(-1.0, min(1.0, radius / dist)))
    d = bulb - eye
    d_len = float(np.linalg.norm(d))
    axial = float(d @ axis)
    phi = math.atan2(float(np.linalg.norm(np.cross(d, axis))), axial)
    if d_len <= bulb_radius:
        return True
    beta = math.asin(bulb_radius / d_len)
    return phi < alpha + beta and axial < dist


def make_plan(config: dict) -> list[dict]:
    """The positions of `Plan::from_config` for a config without force_include/force_skip."""
    p = config["plan"]
    if p.get("force_include") or p.get("force_skip"):
        raise SystemExit("render_mitsuba: plan.force_include / force_skip are not supported")
    g = config["rig"]["geometry"]
    cal = config["calibration"]
    eye = np.array(config["camera"]["eye_mm"], float)
    centre = np.array(config["object"]["centre_mm"], float)
    radius = config["object"]["radius_mm"]
    bulb_r = g["bulb_radius_mm"] + p["occlusion_margin_mm"]
    n = int(round((p["stop_deg"] - p["start_deg"]) / p["step_deg"]))
    grid = [p["start_deg"] + i * p["step_deg"] for i in range(n + 1)]
    positions = []
    for k, h in enumerate(p["heights"]):
        row = []
        for angle in grid:
            rig = lamp_position(g, g["lamp_heights_mm"][h], angle)
            obj = apply_calibration(cal, rig)
            if not occludes(eye, centre, radius, obj, bulb_r):
                row.append((h, angle, rig, obj))
        if p["order"] == "serpentine" and k % 2 == 1:
            row.reverse()
        positions.extend(row)
    return [
        {
            "index": i,
            "height": h,
            "angle_deg": float(a),
            "light_rig": [float(x) for x in rig],
            "light_object": [float(x) for x in obj],
        }
        for i, (h, a, rig, obj) in enumerate(positions)
    ]


# ---------------------------------------------------------------------------------------------
# The camera (docs/session-format.md: P = K [R | t], pixel centres at integers).


class Camera:
    def __init__(self, config: dict):
        c = config["camera"]
        self.w, self.h = WIDTH, HEIGHT
        self.eye = np.array(c["eye_mm"], float)
        target = np.array(c["target_mm"], float)
        up = np.array(c["up"], float)
        fwd = target - self.eye
        fwd /= np.linalg.norm(fwd)
        right = np.cross(fwd, up)
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        self.target, self.up = target, up
        self.R0 = np.stack([right, down, fwd])
        self.K = np.array(
            [[FOCAL_PX, 0, (WIDTH - 1) / 2], [0, FOCAL_PX, (HEIGHT - 1) / 2], [0, 0, 1.0]]
        )
        self.R = self.K @ self.R0
        self.P = np.hstack([self.R, (-self.R @ self.eye)[:, None]])
        self.R_inv = np.linalg.inv(self.R)

    def rays(self, u, v) -> np.ndarray:
        """Unit rays `N[R^-1 (u, v, 1)]`, `[..., 3]`."""
        uv1 = np.stack([u, v, np.ones_like(u)], axis=-1).astype(float)
        d = uv1 @ self.R_inv.T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def all_rays(self) -> np.ndarray:
        v, u = np.mgrid[0 : self.h, 0 : self.w]
        return self.rays(u.astype(float), v.astype(float))

    def fov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(WIDTH / 2.0 / FOCAL_PX))


# ---------------------------------------------------------------------------------------------
# Shapes as triangle meshes with analytic normals and UVs (the synth shapes' dimensions).


def vase_profile(z):
    """`(r, dr/dz)` of `Vase::pot` (src/synth/shapes.rs): 180 mm tall, belly 85 mm."""
    z0, z1 = -90.0, 90.0
    span = z1 - z0
    s = (z - z0) / span
    a, wa = s - 0.38, 0.22
    b, wb = s - 1.0, 0.12
    e1 = np.exp(-((a / wa) ** 2))
    e2 = np.exp(-((b / wb) ** 2))
    r = 35.0 + 50.0 * e1 + 8.0 * e2
    dr = 50.0 * e1 * (-2.0 * a / wa**2) + 8.0 * e2 * (-2.0 * b / wb**2)
    return r, dr / span


def jar_profile(z):
    """A squat jar, 150 mm tall: belly 78 mm at z ~ 5, shoulder into a 34 mm neck."""
    s = (z + 75.0) / 150.0
    a, wa = s - 0.52, 0.30
    b, wb = s - 1.0, 0.08
    e1 = np.exp(-((a / wa) ** 2))
    e2 = np.exp(-((b / wb) ** 2))
    r = 30.0 + 48.0 * e1 + 4.0 * e2
    dr = 48.0 * e1 * (-2.0 * a / wa**2) + 4.0 * e2 * (-2.0 * b / wb**2)
    return r, dr / 150.0


def revolution_mesh(profile, z0, z1, n_theta=720, n_z=400):
    """A closed solid of revolution about z: the side (u = angle from -x, v = height) and two
    flat caps. Returns vertices, faces, normals, uvs (float32/uint32)."""
    th = math.pi + 2.0 * math.pi * np.arange(n_theta + 1) / n_theta  # seam at the back (-x)
    z = np.linspace(z0, z1, n_z + 1)
    r, dr = profile(z)
    T, Zi = np.meshgrid(np.arange(n_theta + 1), np.arange(n_z + 1))
    ct, st = np.cos(th[T]), np.sin(th[T])
    verts = np.stack([r[Zi] * ct, r[Zi] * st, z[Zi]], -1).reshape(-1, 3)
    nrm = np.stack([ct, st, -dr[Zi]], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    uv = np.stack([T / n_theta, Zi / n_z], -1).reshape(-1, 2)
    idx = lambda zi, ti: zi * (n_theta + 1) + ti  # noqa: E731
    zi, ti = np.meshgrid(np.arange(n_z), np.arange(n_theta), indexing="ij")
    a, b, c, d = idx(zi, ti), idx(zi, ti + 1), idx(zi + 1, ti + 1), idx(zi + 1, ti)
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    parts = [(verts, faces, nrm.reshape(-1, 3), uv)]
    for zc, rc, sign in [(z0, r[0], -1.0), (z1, r[-1], 1.0)]:
        ring = np.stack([rc * np.cos(th[:-1]), rc * np.sin(th[:-1]), np.full(n_theta, zc)], -1)
        cv = np.vstack([[0.0, 0.0, zc], ring])
        k = np.arange(n_theta)
        f = np.stack([np.zeros(n_theta, int), 1 + k, 1 + (k + 1) % n_theta], -1)
        if sign < 0:
            f = f[:, [0, 2, 1]]
        cn = np.tile([0.0, 0.0, sign], (n_theta + 1, 1))
        cuv = np.tile([0.5, 0.0 if sign < 0 else 1.0], (n_theta + 1, 1))
        parts.append((cv, f, cn, cuv))
    return merge(parts)


def tile_height(y, z):
    """`(h, dh/dy, dh/dz)` of `Tile::bumpy`'s front face x = h(y, z)."""
    k1 = 2 * math.pi / 45.0
    k2 = 2 * math.pi / 70.0
    ph = k2 * (y + 0.6 * z) + 0.5
    h = 1.2 * np.sin(k1 * y) * np.sin(k1 * z) + 0.8 * np.cos(ph)
    hy = 1.2 * k1 * np.cos(k1 * y) * np.sin(k1 * z) - 0.8 * k2 * np.sin(ph)
    hz = 1.2 * k1 * np.sin(k1 * y) * np.cos(k1 * z) - 0.8 * k2 * 0.6 * np.sin(ph)
    return h, hy, hz


def tile_mesh(half=75.0, thickness=10.0, n=480):
    """The bumpy 150 mm tile facing +x: front face x = h(y, z) (u along y, v along z), four
    sides and a flat back at x = -thickness."""
    s = np.linspace(-half, half, n + 1)
    Z, Y = np.meshgrid(s, s, indexing="ij")  # rows: z, columns: y
    h, hy, hz = tile_height(Y, Z)
    verts = np.stack([h, Y, Z], -1).reshape(-1, 3)
    nrm = np.stack([np.ones_like(h), -hy, -hz], -1)
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    uv = np.stack([(Y + half) / (2 * half), (Z + half) / (2 * half)], -1).reshape(-1, 2)
    zi, yi = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    idx = lambda a, b: a * (n + 1) + b  # noqa: E731
    a, b, c, d = idx(zi, yi), idx(zi, yi + 1), idx(zi + 1, yi + 1), idx(zi + 1, yi)
    # Counter-clockwise seen from +x (the outward normal).
    faces = np.concatenate([np.stack([a, c, b], -1), np.stack([a, d, c], -1)]).reshape(-1, 3)
    parts = [(verts, faces, nrm.reshape(-1, 3), uv)]
    # Sides: each edge of the front face down to the back plane, flat normals.
    edges = [
        (h[0, :], Y[0, :], Z[0, :], [0, 0, -1.0]),
        (h[-1, :], Y[-1, :], Z[-1, :], [0, 0, 1.0]),
        (h[:, 0], Y[:, 0], Z[:, 0], [0, -1.0, 0]),
        (h[:, -1], Y[:, -1], Z[:, -1], [0, 1.0, 0]),
    ]
    for hx, ey, ez, out in edges:
        m = len(hx)
        front = np.stack([hx, ey, ez], -1)
        back = np.stack([np.full(m, -thickness), ey, ez], -1)
        v = np.vstack([front, back])
        k = np.arange(m - 1)
        f = np.concatenate(
            [np.stack([k, k + 1, m + k + 1], -1), np.stack([k, m + k + 1, m + k], -1)]
        )
        # Orient outwards.
        e1 = v[f[0, 1]] - v[f[0, 0]]
        e2 = v[f[0, 2]] - v[f[0, 0]]
        if np.cross(e1, e2) @ np.array(out) < 0:
            f = f[:, [0, 2, 1]]
        parts.append((v, f, np.tile(out, (2 * m, 1)), np.zeros((2 * m, 2))))
    back = np.array(
        [
            [-thickness, -half, -half],
            [-thickness, half, -half],
            [-thickness, half, half],
            [-thickness, -half, half],
        ]
    )
    parts.append(
        (back, np.array([[0, 2, 1], [0, 3, 2]]), np.tile([-1.0, 0, 0], (4, 1)), np.zeros((4, 2)))
    )
    return merge(parts)


def merge(parts):
    vs, fs, ns, us = [], [], [], []
    base = 0
    for v, f, n, u in parts:
        vs.append(v)
        fs.append(f + base)
        ns.append(n)
        us.append(u)
        base += len(v)
    return (
        np.vstack(vs).astype(np.float32),
        np.vstack(fs).astype(np.uint32),
        np.vstack(ns).astype(np.float32),
        np.vstack(us).astype(np.float32),
    )


# ---------------------------------------------------------------------------------------------
# Textures (bitmaps over the meshes' UVs, nearest-texel lookup, seeded).


def cell_albedo(points: np.ndarray, seed: int, cells=120, extent=110.0) -> np.ndarray:
    """3-D Voronoi cells (~40 mm), each one of the palette's colours, at `points` [..., 3]:
    the synth textures' albedo patches."""
    s = Stream(key([seed, DOMAIN_TEXTURE]))
    sites, colours = [], []
    for _ in range(cells):
        sites.append([s.uniform(-extent, extent) for _ in range(3)])
        colours.append(PALETTE[s.next_u64() % len(PALETTE)])
    sites, colours = np.array(sites), np.array(colours)
    flat = points.reshape(-1, 3)
    best = np.concatenate(
        [
            np.argmin(((c[:, None, :] - sites[None]) ** 2).sum(-1), axis=1)
            for c in np.array_split(flat, max(1, len(flat) // 8192))
        ]
    )
    return colours[best].reshape(points.shape)


def waves_field(points: np.ndarray, seed: int, tag: int, wavelengths) -> np.ndarray:
    """Mean of plane waves `sin(k . x + phase)` with seeded directions, in [-1, 1]."""
    s = Stream(key([seed, DOMAIN_TEXTURE, tag]))
    acc = np.zeros(points.shape[:-1])
    for wl in wavelengths:
        k = s.unit_vector() * (2 * math.pi / wl)
        acc += np.sin(points @ k + s.uniform(0, 2 * math.pi))
    return acc / len(wavelengths)


def uv_grid(res_u, res_v):
    """Texel-centre UVs, `[res_v, res_u, 2]` (row = floor(v * res_v), the bitmap's rule)."""
    v, u = np.mgrid[0:res_v, 0:res_u]
    return np.stack([(u + 0.5) / res_u, (v + 0.5) / res_v], -1)


def revolution_points(uv, profile, z0, z1):
    th = math.pi + 2 * math.pi * uv[..., 0]
    z = z0 + (z1 - z0) * uv[..., 1]
    r, _ = profile(z)
    return np.stack([r * np.cos(th), r * np.sin(th), z], -1)


# ---------------------------------------------------------------------------------------------
# The objects.


def plastic(alpha, distribution, albedo_tex):
    return {
        "type": "roughplastic",
        "distribution": distribution,
        "alpha": alpha,
        "int_ior": 1.5,
        "ext_ior": 1.0,
        "nonlinear": False,
        "diffuse_reflectance": albedo_tex,
    }


def bitmap(data: np.ndarray):
    import mitsuba as mi

    return {
        "type": "bitmap",
        "bitmap": mi.Bitmap(np.ascontiguousarray(data.astype(np.float32))),
        "raw": True,
        "filter_type": "nearest",
        "wrap_mode": "clamp",
    }


def object_spec(name: str, seed: int) -> dict:
    """Mesh, BSDF dict, textures (numpy, for the truth) and material records of one object."""
    if name == "vase":
        mesh = revolution_mesh(vase_profile, -90.0, 90.0)
        uv = uv_grid(1024, 256)
        albedo = cell_albedo(revolution_points(uv, vase_profile, -90.0, 90.0), seed)
        bsdf = plastic(0.12, "ggx", bitmap(albedo))
        materials = [{"bsdf": "roughplastic", "distribution": "ggx", "alpha": 0.12, "int_ior": 1.5}]
        return {
            "mesh": mesh,
            "bsdf": bsdf,
            "albedo": albedo,
            "blend": None,
            "materials": materials,
            "scene": "vase",
            "radius": 126.0,
        }
    if name == "tile":
        mesh = tile_mesh()
        uv = uv_grid(512, 512)
        half = 75.0
        pts = np.stack(
            [np.zeros(uv.shape[:2]), -half + 2 * half * uv[..., 0], -half + 2 * half * uv[..., 1]],
            -1,
        )
        albedo = cell_albedo(pts, seed, cells=60, extent=90.0)
        # A fine speckle on top of the cells (texture the fit must carry per pixel).
        speck = waves_field(pts, seed, 7, [6.0, 9.0, 13.0])
        albedo = np.clip(albedo * (1.0 + 0.25 * speck[..., None]), 0.05, 0.85)
        bsdf = plastic(0.2, "beckmann", bitmap(albedo))
        materials = [
            {"bsdf": "roughplastic", "distribution": "beckmann", "alpha": 0.2, "int_ior": 1.5}
        ]
        return {
            "mesh": mesh,
            "bsdf": bsdf,
            "albedo": albedo,
            "blend": None,
            "materials": materials,
            "scene": "tile",
            "radius": 107.0,
        }
    if name == "jar":
        mesh = revolution_mesh(jar_profile, -75.0, 75.0)
        uv = uv_grid(1024, 256)
        pts = revolution_points(uv, jar_profile, -75.0, 75.0)
        albedo = cell_albedo(pts, seed)
        # Two regions with soft (few-mm) borders: a copper-like lustre over part of the glaze.
        field = waves_field(pts, seed, 11, [150.0, 90.0])
        blend = np.clip(0.5 + 4.0 * field, 0.0, 1.0)
        glaze = plastic(0.1, "ggx", bitmap(albedo))
        metal = {"type": "roughconductor", "material": "Cu", "distribution": "ggx", "alpha": 0.25}
        bsdf = {
            "type": "blendbsdf",
            "weight": bitmap(blend[..., None].repeat(3, -1)),
            "bsdf_0": glaze,
            "bsdf_1": metal,
        }
        materials = [
            {"bsdf": "roughplastic", "distribution": "ggx", "alpha": 0.1, "int_ior": 1.5},
            {"bsdf": "roughconductor", "material": "Cu", "distribution": "ggx", "alpha": 0.25},
        ]
        return {
            "mesh": mesh,
            "bsdf": bsdf,
            "albedo": albedo,
            "blend": blend,
            "materials": materials,
            "scene": "two-glaze",
            "radius": 110.0,
        }
    raise SystemExit(f"render_mitsuba: unknown object {name!r} (vase, tile, jar)")


OBJECTS = {"vase": 1, "tile": 2, "jar": 3}  # name -> seed


# ---------------------------------------------------------------------------------------------
# Mitsuba scene.


def mitsuba_mesh(mi, mesh, bsdf):
    v, f, n, uv = mesh
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    m = mi.Mesh("object", len(v), len(f), props, True, True)
    p = mi.traverse(m)
    p["vertex_positions"] = v.ravel()
    p["faces"] = f.ravel()
    p["vertex_normals"] = n.ravel()
    p["vertex_texcoords"] = uv.ravel()
    p.update()
    return m


def build_scene(mi, cam: Camera, spec: dict):
    return mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "path", "max_depth": MAX_DEPTH, "hide_emitters": True},
            "sensor": {
                "type": "perspective",
                "fov": cam.fov_deg(),
                "fov_axis": "x",
                "near_clip": 1.0,
                "to_world": mi.ScalarTransform4f().look_at(
                    origin=list(map(float, cam.eye)),
                    target=list(map(float, cam.target)),
                    up=list(map(float, cam.up)),
                ),
                "film": {
                    "type": "hdrfilm",
                    "width": WIDTH,
                    "height": HEIGHT,
                    "rfilter": {"type": "box"},
                    "pixel_format": "rgb",
                },
                "sampler": {"type": SAMPLER, "sample_count": SPP},
            },
            "object": mitsuba_mesh(mi, spec["mesh"], spec["bsdf"]),
            "lamp": {
                "type": "point",
                "position": [500.0, 0.0, 0.0],
                "intensity": {"type": "rgb", "value": 1.0},
            },
        }
    )


def render_frame(mi, scene, params, light, eta, seed):
    """The float RGB image `[H, W, 3]` (pixel units, before noise) lit by a lamp at `light`."""
    params["lamp.position"] = mi.ScalarPoint3f(*map(float, light))
    params["lamp.intensity.value"] = mi.Color3f(eta * math.pi * FALLOFF_REFERENCE_MM**2)
    params.update()
    img = np.array(mi.render(scene, seed=seed), dtype=np.float64)
    return img * FULL_SCALE * EXPOSURE_S


def quantise(clean: np.ndarray, noise_key: int, void: np.ndarray) -> np.ndarray:
    """`round(clean + sigma z)` clipped to 0..=255, except on `void` pixels (off the mask and
    the renderer's value exactly 0: no lit object in the pixel's footprint), which stay 0. The
    fit never reads them, and noise there would double the size of the PNGs."""
    z = pixel_gaussians(noise_key, WIDTH * HEIGHT).reshape(HEIGHT, WIDTH, 3)
    # Rust's f64::round (half away from zero) on the non-negative side that survives the clip.
    out = np.clip(np.floor(clean + NOISE_SIGMA * z + 0.5), 0, 255)
    out[void & (clean == 0.0).all(-1)] = 0
    return out.astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# Ground truth: ray-cast distances, the mask fixed point, eq 11 stencil normals.

OFFSETS = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]  # own, left, right, up, down


def stencil_normals(cam: Camera, lam: np.ndarray, mask: np.ndarray):
    """Eq 11 normals of every mask pixel from the distance map `lam` under the model's boundary
    rule (src/model/normal.rs): `[H, W, 3]`, NaN where there is no stencil or it is degenerate."""
    h, w = mask.shape
    rays = cam.all_rays()
    x = cam.eye + lam[..., None] * rays
    pad = lambda a, fill: np.pad(
        a, [(1, 1), (1, 1)] + [(0, 0)] * (a.ndim - 2), constant_values=fill
    )  # noqa: E731
    mp, xp = pad(mask, False), pad(x, np.nan)
    sh = lambda a, du, dv: a[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]  # noqa: E731
    left, right, up, down = (sh(mp, *o) for o in OFFSETS[1:])
    xl, xr, xu, xd = (sh(xp, *o) for o in OFFSETS[1:])
    tu = np.where((left & right)[..., None], xr - xl, np.where(right[..., None], xr - x, x - xl))
    tu = np.where((~left & ~right)[..., None], np.nan, tu)
    # t_v = x_up - x_down (up is v - 1): central, or one-sided with the pixel itself.
    tv = np.where((up & down)[..., None], xu - xd, np.where(down[..., None], x - xd, xu - x))
    tv = np.where((~up & ~down)[..., None], np.nan, tv)
    m = np.cross(tu, tv)
    ln = np.linalg.norm(m, axis=-1)
    ok = (
        mask
        & np.isfinite(ln)
        & (ln > 1e-12 * np.linalg.norm(tu, axis=-1) * np.linalg.norm(tv, axis=-1))
    )
    n = np.where(ok[..., None], m / np.where(ln > 0, ln, 1.0)[..., None], np.nan)
    return n, ok


def has_stencil(mask):
    h, w = mask.shape
    mp = np.pad(mask, 1, constant_values=False)
    sh = lambda du, dv: mp[1 + dv : 1 + dv + h, 1 + du : 1 + du + w]  # noqa: E731
    return mask & (sh(-1, 0) | sh(1, 0)) & (sh(0, -1) | sh(0, 1))


def fixed_point_mask(cam, lam, hit):
    """`GroundTruth::compute`'s rule: drop pixels without a stencil, or with a degenerate one,
    until nothing changes."""
    mask = hit.copy()
    while True:
        while True:
            keep = has_stencil(mask)
            if (keep == mask).all():
                break
            mask = keep
        n, ok = stencil_normals(cam, lam, mask)
        if (ok == mask).all():
            return mask, n
        mask = ok


def angle_stats(errors):
    e = np.sort(np.asarray(errors, float))
    n = len(e)
    at = lambda q: float(e[int(round((n - 1) * q))]) if n else 0.0  # noqa: E731
    return {"count": n, "median_deg": at(0.5), "p95_deg": at(0.95), "max_deg": at(1.0)}


def angles_deg(a, b):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def range_map(truth_lam: np.ndarray, mask: np.ndarray, seed: int) -> np.ndarray:
    """`range::range_map` with `--range-noise paper` (no holes, no spikes)."""
    h, w = mask.shape
    base = key([seed, DOMAIN_RANGE])
    s = Stream(key([base, 1]))
    amplitude = SMOOTH_RMS_MM * math.sqrt(2.0 / WAVES)
    waves = []
    for _ in range(WAVES):
        d = s.uniform(0.0, 2 * math.pi)
        k = 2 * math.pi / (s.uniform(0.05, 0.15) * w)
        waves.append((k * math.cos(d), k * math.sin(d), s.uniform(0.0, 2 * math.pi)))
    white = key([base, 2])
    out = np.full((h, w), np.nan)
    for i in np.flatnonzero(mask.ravel()):
        u, v = i % w + 0.5, i // w + 0.5
        smooth = sum(math.sin(ku * u + kv * v + ph) for ku, kv, ph in waves) * amplitude
        out.flat[i] = (
            truth_lam.flat[i] + smooth + WHITE_SIGMA_MM * Stream(key([white, int(i)])).gaussian()
        )
    return out


# ---------------------------------------------------------------------------------------------
# Equivalent eq 2 bases of the microfacet BSDFs (for the truth block's comparisons only).


def equivalent_lobe(mi, bsdf_dict, incidence_deg=20.0):
    """`(s_rgb, rho, k_diffuse)`: the eq 2 lobe `s exp(rho alpha^2) / cos gamma` closest (log
    least squares, weighted by value, over the lobe above 5 % of its peak) to the BSDF's
    specular part `pi f cos beta` in a mirror configuration at `incidence_deg`, tilting the
    normal by the half-vector angle alpha; `k_diffuse`: `pi f / (albedo cos beta)` of the
    diffuse part far from the highlight (at unit albedo)."""
    bsdf = mi.load_dict(bsdf_dict)
    ctx = mi.BSDFContext()

    def value(n_tilt, wi_w, wo_w):
        si = mi.SurfaceInteraction3f()
        n = mi.Vector3f(*n_tilt)
        si.sh_frame = mi.Frame3f(n)
        si.n = n
        si.wi = si.to_local(mi.Vector3f(*wi_w))
        si.uv = mi.Point2f(0.5, 0.5)
        return np.array(bsdf.eval(ctx, si, si.to_local(mi.Vector3f(*wo_w))), float)

    t = math.radians(incidence_deg)
    wi = [math.sin(t), 0.0, math.cos(t)]
    wo = [-math.sin(t), 0.0, math.cos(t)]
    alphas = np.radians(np.linspace(0.0, 30.0, 121))
    vals = []
    for a in alphas:
        n = [0.0, math.sin(a), math.cos(a)]  # tilt across the plane of incidence
        f_cos = value(n, wi, wo)  # f * cos(beta), beta the angle of wo (the light) to n
        cos_gamma = wi[1] * n[1] + wi[2] * n[2]
        vals.append(math.pi * f_cos * cos_gamma)
    vals = np.array(vals)
    lum = vals.mean(1)
    keep = lum > 0.05 * lum.max()
    wts = lum[keep]
    A = np.stack([np.ones(keep.sum()), alphas[keep] ** 2], 1)
    sol = np.linalg.lstsq(A * wts[:, None], np.log(lum[keep]) * wts, rcond=None)[0]
    rho = float(sol[1])
    s = [
        float(
            np.exp(
                np.linalg.lstsq(
                    A * wts[:, None], np.log(np.maximum(vals[keep, c], 1e-12)) * wts, rcond=None
                )[0][0]
            )
        )
        for c in range(3)
    ]
    return s, rho


def diffuse_factor(mi, bsdf_dict):
    """`pi f / cos beta` of the BSDF at unit albedo far from its highlight, minus the same with
    albedo 0 (the specular part): the factor from albedo to the model's diffuse weight."""
    res = []
    for albedo in (1.0, 0.0):
        d = dict(bsdf_dict)
        d["diffuse_reflectance"] = {"type": "rgb", "value": albedo}
        bsdf = mi.load_dict(d)
        si = mi.SurfaceInteraction3f()
        si.sh_frame = mi.Frame3f(mi.Vector3f(0, 0, 1))
        si.n = mi.Vector3f(0, 0, 1)
        si.wi = mi.Vector3f(0.0, 0.0, 1.0)
        b = math.radians(30.0)
        wo = mi.Vector3f(math.sin(b), 0.0, math.cos(b))
        res.append(
            np.array(bsdf.eval(mi.BSDFContext(), si, wo), float).mean() * math.pi / math.cos(b)
        )
    return res[0] - res[1]


# ---------------------------------------------------------------------------------------------
# Files.


def png_rgb8(img: np.ndarray) -> bytes:
    """A deterministic 8-bit PNG (no row filter: smallest on noisy frames; zlib level 9)."""
    h, w, c = img.shape
    colour = {1: 0, 3: 2}[c]
    a = np.ascontiguousarray(img, dtype=np.uint8).reshape(h, w * c)
    raw = b"".join(b"\x00" + a[r].tobytes() for r in range(h))

    def chunk(tag, data):
        return (
            struct.pack(">I", len(data))
            + tag
            + data
            + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)
        )

    ihdr = struct.pack(">IIBBBBB", w, h, 8, colour, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


def npy_f32(a: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(a.astype("<f4")), allow_pickle=False)
    return buf.getvalue()


def write(path: Path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def dump_json(obj) -> bytes:
    return (json.dumps(obj, indent=2) + "\n").encode()


# ---------------------------------------------------------------------------------------------
# One session.


def render_session(mi, name: str, out: Path, config: dict, log, max_frames=0):
    seed = OBJECTS[name]
    t0 = time.time()
    cam = Camera(config)
    spec = object_spec(name, seed)
    scene = build_scene(mi, cam, spec)
    params = mi.traverse(scene)
    in_force = config["calibration"]
    true_cal = paper_calibration(seed, in_force)
    plan = make_plan(config)
    if max_frames:
        plan = plan[:max_frames]

    # Truth: one primary ray per pixel centre along btfrig's ray.
    rays = cam.all_rays()
    h, w = HEIGHT, WIDTH
    lam = np.full((h, w), np.nan)
    analytic = np.full((h, w, 3), np.nan)
    albedo = np.full((h, w, 3), np.nan)
    blend = np.zeros((h, w))
    sis = {}
    tex_albedo = mi.load_dict(bitmap(spec["albedo"]))
    tex_blend = (
        mi.load_dict(bitmap(spec["blend"][..., None].repeat(3, -1)))
        if spec["blend"] is not None
        else None
    )
    origin = mi.Point3f(*map(float, cam.eye))
    for v in range(h):
        for u in range(w):
            d = rays[v, u]
            si = scene.ray_intersect(mi.Ray3f(origin, mi.Vector3f(*map(float, d))))
            if si.is_valid():
                lam[v, u] = float(si.t)
                analytic[v, u] = np.array(si.sh_frame.n, float)
                albedo[v, u] = np.array(tex_albedo.eval(si), float)
                if tex_blend is not None:
                    blend[v, u] = float(np.array(tex_blend.eval(si), float)[0])
                sis[v * w + u] = si
    hit = np.isfinite(lam)
    mask, normals = fixed_point_mask(cam, lam, hit)
    log(
        f"{name}: {int(hit.sum())} pixels hit, {int(mask.sum())} in the mask ({time.time() - t0:.1f} s)"
    )

    # Equivalent eq 2 bases and the per-pixel true weights.
    mats = spec["materials"]
    glaze_bsdf = spec["bsdf"]["bsdf_0"] if spec["blend"] is not None else spec["bsdf"]
    glaze_spec = dict(glaze_bsdf, diffuse_reflectance={"type": "rgb", "value": 0.0})
    s1, rho1 = equivalent_lobe(mi, glaze_spec)
    k_d = diffuse_factor(mi, dict(glaze_bsdf))
    bases = [
        {"d": [1.0, 0.0, 0.0], "s": [0.0, 0.0, 0.0], "rho": -1.0},
        {"d": [0.0, 1.0, 0.0], "s": [0.0, 0.0, 0.0], "rho": -1.0},
        {"d": [0.0, 0.0, 1.0], "s": [0.0, 0.0, 0.0], "rho": -1.0},
        {"d": [0.0, 0.0, 0.0], "s": s1, "rho": rho1},
    ]
    mats[0]["equivalent_basis"] = bases[3]
    mats[0]["diffuse_weight_per_albedo"] = k_d
    if spec["blend"] is not None:
        s2, rho2 = equivalent_lobe(mi, spec["bsdf"]["bsdf_1"])
        bases.append({"d": [0.0, 0.0, 0.0], "s": s2, "rho": rho2})
        mats[1]["equivalent_basis"] = bases[4]
    nb = len(bases)
    weights = np.full((h, w, nb), np.nan)
    b = np.where(mask, blend, 0.0)
    weights[..., :3] = k_d * albedo * (1.0 - b)[..., None]
    weights[..., 3] = 1.0 - b
    if nb == 5:
        weights[..., 4] = b
    weights[~mask] = np.nan
    lam_m = np.where(mask, lam, np.nan)
    analytic[~mask] = np.nan

    # Frames.
    frames, lights = [], []
    x = cam.eye + lam_m[..., None] * rays
    view = cam.eye - x
    view /= np.linalg.norm(view, axis=-1, keepdims=True)
    cos_gamma = (normals * view).sum(-1)
    noise_pairs = []
    stats = {"saturated": 0, "usable": 0, "shadowed": 0, "observations": 0}
    for p in plan:
        fi = p["index"]
        l_true = apply_calibration(true_cal, p["light_rig"])
        eta = true_cal["eta"][p["height"]]
        mseed = key([seed, DOMAIN_MITSUBA, fi]) & 0x7FFF_FFFF
        clean = render_frame(mi, scene, params, l_true, eta, mseed)
        nkey = key([seed, DOMAIN_FRAME, p["height"], millidegrees(p["angle_deg"]) & M64])
        img = quantise(clean, nkey, ~mask)
        png = png_rgb8(img)
        rel = f"frames/{fi:04d}.png"
        write(out / rel, png)
        if fi % NOISE_EVERY == 0:
            clean2 = render_frame(mi, scene, params, l_true, eta, (mseed ^ 0x5A5A5A5) & 0x7FFF_FFFF)
            img2 = quantise(clean2, key([nkey, 2]), ~mask)
            noise_pairs.append((img, img2, clean, clean2))
        # Counts at the truth.
        to_l = l_true - x
        to_l /= np.linalg.norm(to_l, axis=-1, keepdims=True)
        cos_beta = (normals * to_l).sum(-1)
        usable = mask & (cos_beta > COS_BETA_MIN) & (cos_gamma > COS_GAMMA_MIN)
        saturated = mask & (img == SATURATION).any(-1)
        lp = mi.Point3f(*map(float, l_true))
        shadowed = 0
        for i in np.flatnonzero((mask & (cos_beta > 0)).ravel()):
            if scene.ray_test(sis[int(i)].spawn_ray_to(lp)):
                shadowed += 1
        lights.append(
            {
                "index": fi,
                "height": p["height"],
                "angle_deg": p["angle_deg"],
                "light_object": [float(c) for c in l_true],
                "eta": eta,
                "saturated": int(saturated.sum()),
                "usable": int(usable.sum()),
                "shadowed": shadowed,
            }
        )
        for k in ("saturated", "usable", "shadowed"):
            stats[k] += lights[-1][k]
        stats["observations"] += int(mask.sum())
        frames.append(
            {
                "index": fi,
                "file": rel,
                "height": p["height"],
                "angle_deg": p["angle_deg"],
                "light_rig": p["light_rig"],
                "light_object": p["light_object"],
                "exposure_s": EXPOSURE_S,
                "sha256": hashlib.sha256(png).hexdigest(),
                "flags": [],
            }
        )
        if fi % 10 == 0:
            log(f"{name}: frame {fi + 1}/{len(plan)} ({time.time() - t0:.0f} s)")

    # Noise level: two renders with different seeds (Monte Carlo and sigma), over mask pixels
    # unsaturated in both: RMS of the difference / sqrt 2.
    # Also over lit pixels only (clean value >= 10 in every channel of both), where clipping at
    # 0 does not hide part of the noise.
    diffs, mc, lit = [], [], []
    for a, b2, c1, c2 in noise_pairs:
        ok = mask & (a < SATURATION).all(-1) & (b2 < SATURATION).all(-1)
        bright = ok & (c1 >= 10).all(-1) & (c2 >= 10).all(-1)
        d = a.astype(float) - b2.astype(float)
        diffs.append(d[ok].ravel())
        lit.append(d[bright].ravel())
        mc.append((c1 - c2)[ok].ravel())
    rms = lambda parts: float(np.sqrt(np.mean(np.concatenate(parts) ** 2) / 2.0))  # noqa: E731
    noise_rms, mc_rms, lit_rms = rms(diffs), rms(mc), rms(lit)

    # Mask, range, truth arrays.
    write(out / "mask.png", png_rgb8((mask * 255).astype(np.uint8)[..., None]))
    rng = range_map(lam_m, mask, seed)
    write(out / "range.npy", npy_f32(rng))
    range_n, _ = stencil_normals(cam, np.where(mask, rng, np.nan), mask)
    grazing_ok = mask & (cos_gamma > COS_GAMMA_MIN)
    ok_r = grazing_ok & np.isfinite(range_n).all(-1)
    range_err = angle_stats(angles_deg(range_n[ok_r], normals[ok_r]))
    stencil_err = angle_stats(angles_deg(normals[grazing_ok], analytic[grazing_ok]))
    normals_out = np.where(mask[..., None], normals, np.nan)
    arrays = {
        "distance.npy": lam_m,
        "weights.npy": weights,
        "normals.npy": normals_out,
        "normals_analytic.npy": analytic,
    }
    for fname, arr in arrays.items():
        write(out / "truth" / fname, npy_f32(arr))
    truth = {
        "format_version": 1,
        "scene": spec["scene"],
        "seed": seed,
        "intensity_scale": FULL_SCALE * EXPOSURE_S,
        "noise_sigma": NOISE_SIGMA,
        # The renders' own noise floor (measured), where synth writes sqrt(sigma^2 + 1/12).
        "expected_rms_at_truth": noise_rms,
        "saturation": SATURATION,
        "bases": bases,
        "calibration": true_cal,
        "calibration_in_force": in_force,
        "calibration_error": "paper",
        "range_noise": {
            "kind": "paper",
            "holes": False,
            "spikes": False,
            "smooth_rms_mm": SMOOTH_RMS_MM,
            "white_sigma_mm": WHITE_SIGMA_MM,
        },
        "cast_shadows": True,
        "object_pixels": int(mask.sum()),
        "distance": "distance.npy",
        "weights": "weights.npy",
        "normals": "normals.npy",
        "normals_analytic": "normals_analytic.npy",
        "lights": lights,
        "range_normal_error": range_err,
        "stencil_normal_error": stencil_err,
        # Beyond synth's truth.json: how these frames were made.
        "object": name,
        "noise_rms": noise_rms,
        "noise_rms_monte_carlo": mc_rms,
        "noise_rms_lit": lit_rms,
        "noise_rms_frames": [p["index"] for p in plan if p["index"] % NOISE_EVERY == 0],
        "falloff": "inverse-square",
        "falloff_reference_mm": FALLOFF_REFERENCE_MM,
        "renderer": {
            "name": "mitsuba",
            "version": MITSUBA_VERSION,
            "variant": VARIANT,
            "integrator": "path",
            "max_depth": MAX_DEPTH,
            "spp": SPP,
            "rfilter": "box",
            "lamp": "point, intensity eta_h * pi * falloff_reference_mm^2",
        },
        "materials": mats,
        "weights_note": "weights: diffuse = diffuse_weight_per_albedo * albedo * (1 - blend), "
        "then the glaze's specular weight 1 - blend, then (two materials) blend; bases: each "
        "BSDF's nearest eq 2 lobe (render_mitsuba.py equivalent_lobe), an approximation",
    }
    write(out / "truth" / "truth.json", dump_json(truth))
    P = cam.P
    manifest = {
        "format_version": 1,
        "name": f"mitsuba-{name}-seed{seed}",
        "source": "mitsuba",
        "camera": {
            "width": WIDTH,
            "height": HEIGHT,
            "projection": [[float(P[r, c]) for c in range(4)] for r in range(3)],
            "bit_depth": 8,
            "response": "linear",
            "saturation": SATURATION,
            "exposure_s": EXPOSURE_S,
        },
        "rig": {
            "lamp_heights_mm": config["rig"]["geometry"]["lamp_heights_mm"],
            "radius_mm": config["rig"]["geometry"]["radius_mm"],
            "axis_mm": config["rig"]["geometry"]["axis_mm"],
            "bulb_radius_mm": config["rig"]["geometry"]["bulb_radius_mm"],
        },
        "calibration": in_force,
        "plan": plan,
        "mask": "mask.png",
        "range": "range.npy",
        "truth": "truth/truth.json",
        "frames": frames,
        "complete": True,
    }
    write(out / "session.json", dump_json(manifest))
    obs = max(stats["observations"], 1)
    log(
        f"{name}: {len(frames)} frames, {int(mask.sum())} object pixels, noise RMS {noise_rms:.3f} "
        f"(lit {lit_rms:.3f}, Monte Carlo {mc_rms:.3f}), {100 * stats['saturated'] / obs:.2f}% saturated, "
        f"{100 * stats['shadowed'] / obs:.2f}% shadowed, range normals median "
        f"{range_err['median_deg']:.1f} deg, {time.time() - t0:.0f} s"
    )


def load_config() -> dict:
    with open(REPO / "config" / "default.toml", "rb") as f:
        return tomllib.load(f)


def files_of(d: Path) -> dict:
    return {
        str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(d.rglob("*"))
        if p.is_file()
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, help="directory to write mitsuba-<object>/ sessions into")
    ap.add_argument("--objects", default=",".join(OBJECTS), help="comma-separated: vase,tile,jar")
    ap.add_argument("--verify", type=Path, help="re-render and compare byte for byte with DIR")
    ap.add_argument("--force", action="store_true", help="replace existing session directories")
    ap.add_argument("--max-frames", type=int, default=0, help=argparse.SUPPRESS)  # quick looks only
    args = ap.parse_args()
    if (args.out is None) == (args.verify is None):
        ap.error("give exactly one of --out DIR or --verify DIR")
    import mitsuba as mi

    if mi.__version__ != MITSUBA_VERSION:
        sys.exit(
            f"render_mitsuba: Mitsuba {MITSUBA_VERSION} is pinned, found {mi.__version__} "
            f"(pip install mitsuba=={MITSUBA_VERSION})"
        )
    mi.set_variant(VARIANT)
    config = load_config()
    names = [n for n in args.objects.split(",") if n]
    log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
    if args.verify:
        bad = 0
        with tempfile.TemporaryDirectory() as tmp:
            for n in names:
                render_session(mi, n, Path(tmp) / f"mitsuba-{n}", config, log)
                want = files_of(args.verify / f"mitsuba-{n}")
                got = files_of(Path(tmp) / f"mitsuba-{n}")
                diff = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
                bad += len(diff)
                print(
                    f"mitsuba-{n}: {len(got)} files, {len(diff)} differ"
                    + (f": {diff[:5]}" if diff else "")
                )
        sys.exit(1 if bad else 0)
    for n in names:
        d = args.out / f"mitsuba-{n}"
        if d.exists() and any(d.iterdir()):
            if not args.force:
                sys.exit(f"render_mitsuba: {d} exists and is not empty (use --force to replace it)")
            shutil.rmtree(d)
        render_session(mi, n, d, config, log, args.max_frames)


if __name__ == "__main__":
    main()
