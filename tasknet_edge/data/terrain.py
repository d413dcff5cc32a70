"""SYNTHETIC Mars-like terrain images in the 8 classes of the HiRISE v3 landmark set.

No HiRISE (or any orbital) image set ships in a package here, so the terrain recipe trains on
images drawn by this generator.  They are *not* HiRISE images; they are physically motivated
stand-ins, so that the compression experiments have a task net whose features come from
geometry and albedo rather than from a lookup of pixel statistics:

* a fractal (1/f^beta power spectrum) height field and a separate fractal albedo field;
* impact craters with power-law radii (N(>R) ~ R^-2): parabolic bowl, raised rim, ejecta
  blanket thinning as (r/R)^-3, degraded (shallower, infilled) when old;
* class features drawn into height and albedo (dunes as wind-aligned asymmetric ridges or
  barchans, dark slope streaks on a dust-mantled slope, flat-floored pits in a bright CO2 ice
  layer, radial branching troughs, bright rays around a fresh crater);
* Lambertian hillshading from a random sun azimuth and elevation, with cast shadows and sky
  light, then a per-image contrast stretch (like a browse product), optical blur, shot and
  read noise, 8-bit quantization.

Every image is a pure function of its own integer seed, so the train, valid and test splits
come from disjoint seed ranges and any image can be regenerated alone.  The label of image
seed ``s`` is ``s % 8``, so any 8 consecutive seeds hold one image of each class.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

import numpy as np

from tasknet_edge.errors import decode_errors
from tasknet_edge.store.artifacts import atomic_path

GENERATOR_VERSION = 1

# HiRISE v3 (Zenodo 2538136) landmarks_map-proj-v3_classmap.csv order: the label ids of its
# labels-map-proj-v3.txt are indices into this tuple.
CLASSES: tuple[str, ...] = ("other", "crater", "dark dune", "slope streak", "bright dune", "impact ejecta",
                            "swiss cheese", "spider")

# Seed ranges of the recipe's splits: disjoint by construction (each split is far below 10^7).
SPLIT_SEEDS = {"train": 0, "valid": 10_000_000, "test": 20_000_000}

Arr = np.ndarray
Rng = np.random.Generator


def config(size: int = 64) -> dict:
    """What determines the generated pixels (hashed into cache keys and manifests)."""
    return {"generator": "tasknet_edge.data.terrain", "version": GENERATOR_VERSION, "size": int(size),
            "classes": list(CLASSES)}


def config_hash(size: int = 64) -> str:
    return hashlib.sha256(json.dumps(config(size), sort_keys=True).encode()).hexdigest()


# --------------------------------------------------------------------------- grids and fields


@functools.lru_cache(maxsize=8)
def _grid(size: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel-centre coordinates in units of the image width, centred on 0: x, y in [-0.5, 0.5)."""
    c = (np.arange(size, dtype=np.float64) + 0.5) / size - 0.5
    y, x = np.meshgrid(c, c, indexing="ij")
    y.flags.writeable = False
    x.flags.writeable = False
    return x, y


@functools.lru_cache(maxsize=8)
def _freq2(size: int) -> np.ndarray:
    """Squared spatial frequency (cycles per pixel) on the rfft2 grid."""
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f2 = fy * fy + fx * fx
    f2.flags.writeable = False
    return f2


def _fractal(rng: np.random.Generator, size: int, beta: float, fmin: float = 0.0) -> np.ndarray:
    """Gaussian random field with power spectrum ~ f^-beta (beta ~ 2-4 for natural terrain), std 1.

    ``fmin`` (cycles/pixel) suppresses wavelengths longer than 1/fmin.
    """
    f2 = _freq2(size)
    amp = np.zeros_like(f2)
    nz = f2 > 0
    amp[nz] = f2[nz] ** (-beta / 4.0)
    if fmin > 0:
        amp *= 1.0 - np.exp(-f2 / (fmin * fmin))
    spec = (rng.standard_normal(f2.shape) + 1j * rng.standard_normal(f2.shape)) * amp
    field = np.fft.irfft2(spec, s=(size, size))
    sd = field.std()
    return field / sd if sd > 0 else field


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur (sigma in pixels) by FFT; periodic edges, fine for the small sigmas used."""
    if sigma <= 0:
        return img
    size = img.shape[0]
    k = np.exp(-2.0 * np.pi ** 2 * sigma * sigma * _freq2(size))
    return np.fft.irfft2(np.fft.rfft2(img) * k, s=img.shape)


def _splat(px: np.ndarray, py: np.ndarray, w: np.ndarray, size: int) -> np.ndarray:
    """Bilinear splat of weighted points (pixel coordinates) onto a size x size grid."""
    x0 = np.floor(px).astype(np.int64)
    y0 = np.floor(py).astype(np.int64)
    fx = px - x0
    fy = py - y0
    out = np.zeros(size * size)
    for dx, dy, ww in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)), (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
        xi = x0 + dx
        yi = y0 + dy
        ok = (xi >= 0) & (xi < size) & (yi >= 0) & (yi < size)
        out += np.bincount(yi[ok] * size + xi[ok], weights=(w * ww)[ok], minlength=size * size)
    return out.reshape(size, size)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _rotated(x: np.ndarray, y: np.ndarray, cx: float, cy: float, ang: float) -> tuple[np.ndarray, np.ndarray]:
    """Coordinates (s along direction ``ang``, t across it) about (cx, cy)."""
    c, s = np.cos(ang), np.sin(ang)
    dx, dy = x - cx, y - cy
    return dx * c + dy * s, -dx * s + dy * c


def _powerlaw(rng: np.random.Generator, rmin: float, rmax: float, n: int | None = None,
              slope: float = 2.0) -> np.ndarray:
    """Radii with a cumulative size-frequency distribution N(>R) ~ R^-slope on [rmin, rmax]."""
    u = rng.random(n)
    a, b = rmin ** -slope, rmax ** -slope
    return (a - u * (a - b)) ** (-1.0 / slope)


# --------------------------------------------------------------------------- landforms


def _crater(x: Arr, y: Arr, cx: float, cy: float, radius: float, fresh: float, rng: Rng,
            floor: float = 0.0) -> tuple[Arr, Arr]:
    """Height of a simple crater (units of image width): bowl, raised rim, ejecta blanket.

    depth/diameter ~ 0.2 and rim height ~ 0.04 D when fresh (``fresh`` = 1); old craters are
    shallower with a softened rim.  ``floor`` in [0, 1) flattens the bottom (infill).
    """
    dist = np.sqrt((x - cx) ** 2 + (y - cy) ** 2)
    # slightly non-circular rim (low-order harmonics), as real craters are
    th = np.arctan2(y - cy, x - cx)
    k = rng.integers(2, 5)
    wob = 1.0 + 0.06 * rng.random() * np.cos(k * th + rng.random() * 6.28) + 0.03 * np.cos(
        (k + 1) * th + rng.random() * 6.28)
    rho = dist / (radius * wob)
    depth = 0.4 * radius * fresh
    rim = 0.08 * radius * (0.3 + 0.7 * fresh)
    inside = rim - depth + depth * rho * rho
    if floor > 0:
        inside = np.maximum(inside, rim - depth * (1.0 - floor))
    outside = rim * np.maximum(rho, 1.0) ** -3.0
    return np.where(rho < 1.0, inside, outside), rho


def _background_craters(rng: Rng, x: Arr, y: Arr, size: int, h: Arr, mean_count: float,
                        rmax: float = 0.05) -> None:
    """Small superposed craters, on every class (a nuisance that also makes 'other' non-empty)."""
    for _ in range(rng.poisson(mean_count)):
        r = float(_powerlaw(rng, 1.6 / size, rmax))
        cx, cy = rng.uniform(-0.55, 0.55, 2)
        hh, _ = _crater(x, y, cx, cy, r, rng.uniform(0.2, 1.0), rng)
        h += hh


def _ridge_profile(phase: np.ndarray, q: float) -> np.ndarray:
    """Asymmetric triangle wave in [0, 1]: gentle stoss over a fraction q, steep lee (slip face)."""
    p = phase - np.floor(phase)
    return np.where(p < q, p / q, (1.0 - p) / (1.0 - q))


def _dunes(rng: Rng, x: Arr, y: Arr, size: int, bright: bool) -> tuple[Arr, Arr]:
    """Wind-aligned dunes: sinuous transverse ridges, or a field of barchans.  Returns (h, sand mask)."""
    wind = rng.uniform(0, 2 * np.pi)
    s, t = _rotated(x, y, 0.0, 0.0, wind)
    if rng.random() < (0.55 if not bright else 0.7):
        # transverse ridges (bright: often transverse aeolian ridges, more symmetric, shorter)
        lam = rng.uniform(0.08, 0.22) if bright else rng.uniform(0.1, 0.3)
        q = rng.uniform(0.5, 0.75) if bright else rng.uniform(0.62, 0.85)
        warp = _fractal(rng, size, 3.5) * rng.uniform(0.15, 0.5)
        wig = 0.2 * np.sin(2 * np.pi * t / rng.uniform(0.3, 1.0) + rng.random() * 6.28) * rng.random()
        prof = _ridge_profile(s / lam + warp + wig, q)
        height = 0.55 * (1.0 - q) * lam * rng.uniform(0.5, 1.0)
        env = 0.65 + 0.35 * _fractal(rng, size, 4.0)
        h = height * prof * np.clip(env, 0.2, 1.2)
        thr = rng.uniform(0.0, 0.35)
        mask = _smoothstep((prof - thr) / 0.25)
    else:
        h = np.zeros_like(x)
        mask = np.zeros_like(x)
        n = rng.integers(2, 7)
        scale = rng.uniform(0.12, 0.3)
        for _ in range(n):
            w = scale * rng.uniform(0.6, 1.3)
            cx, cy = rng.uniform(-0.45, 0.45, 2)
            ss, tt = _rotated(x, y, cx, cy, wind + rng.normal(0, 0.12))
            tn = tt / w
            lat = np.clip(1.0 - tn * tn, 0.0, None)  # lateral envelope: horns are lower
            ds = ss - 0.6 * w * tn * tn  # crest curves downwind: a crescent
            stoss, lee = 0.9 * w, 0.18 * w
            prof = np.where(ds < 0, 1.0 + ds / stoss, 1.0 - ds / lee)
            prof = np.clip(prof, 0.0, None) * lat
            hh = 0.22 * w * prof
            h = np.maximum(h, hh)
            mask = np.maximum(mask, _smoothstep(prof / 0.15))
    return h, mask


def _slope_streaks(rng: Rng, x: Arr, y: Arr, size: int) -> tuple[Arr, Arr]:
    """Dark, downslope-elongated fans on a dust-mantled slope.  Returns (tilt height, darkening in [0,1])."""
    down = rng.uniform(0, 2 * np.pi)
    grade = rng.uniform(0.25, 0.7)
    s, t = _rotated(x, y, 0.0, 0.0, down)
    tilt = -grade * s
    dark = np.zeros_like(x)
    meander = _fractal(rng, size, 4.0) * rng.uniform(0.005, 0.02)
    for _ in range(rng.integers(1, 8)):
        s0 = rng.uniform(-0.6, 0.2)
        length = rng.uniform(0.25, 0.9)
        t0 = rng.uniform(-0.42, 0.42)
        w0 = rng.uniform(0.004, 0.012)
        spread = rng.uniform(0.01, 0.08)
        ds = s - s0
        width = w0 + spread * np.clip(ds, 0.0, None)
        along = _smoothstep(ds / 0.03) * (1.0 - _smoothstep((ds - length) / (0.25 * length)))
        across = np.exp(-(((t - t0 - meander) / width) ** 2))
        dark = np.maximum(dark, rng.uniform(0.35, 1.0) * along * across)
    return tilt, dark


def _swiss_cheese(rng: Rng, x: Arr, y: Arr, size: int) -> tuple[Arr, Arr]:
    """Flat-floored, steep-walled pits in a CO2 ice slab.  Returns (height, pit-floor mask)."""
    field = np.full_like(x, -1.0)
    n = rng.integers(4, 22)
    rmax = rng.uniform(0.1, 0.22)
    radii = _powerlaw(rng, 0.035, rmax, n, slope=1.5)
    squash = rng.uniform(0.6, 1.0)  # pits often elongated in one direction
    ang = rng.uniform(0, np.pi)
    for r in radii:
        cx, cy = rng.uniform(-0.55, 0.55, 2)
        ss, tt = _rotated(x, y, cx, cy, ang)
        dist = np.sqrt(ss * ss + (tt / squash) ** 2)
        th = np.arctan2(tt, ss)
        edge = r * (1.0 + 0.12 * rng.random() * np.cos(3 * th + rng.random() * 6.28)
                    + 0.08 * rng.random() * np.cos(5 * th + rng.random() * 6.28))
        field = np.maximum(field, 1.0 - dist / edge)
    field = field + 0.06 * _fractal(rng, size, 3.0)
    wall = rng.uniform(0.6, 1.6) / size  # sharp edges: one or two pixels of wall
    pit = _smoothstep(field / (wall / 0.1) + 0.5)
    depth = rng.uniform(0.02, 0.05)
    return -depth * pit, pit


def _spider(rng: Rng, x: Arr, y: Arr, size: int) -> tuple[Arr, Arr]:
    """Araneiform terrain: radial, branching troughs from a centre.  Returns (trough density, broad fans)."""
    cx, cy = rng.normal(0, 0.08, 2)
    pts_x, pts_y, pts_w = [], [], []
    step = 0.5 / size
    n_arms = rng.integers(5, 15)
    reach = rng.uniform(0.2, 0.45)
    curl = rng.uniform(0.02, 0.12)

    def arm(x0: float, y0: float, ang: float, length: float, weight: float, depth: int) -> None:
        n = max(int(length / step), 2)
        angs = ang + np.cumsum(rng.normal(0, curl, n))
        xs = x0 + np.cumsum(np.cos(angs)) * step
        ys = y0 + np.cumsum(np.sin(angs)) * step
        taper = weight * (1.0 - 0.7 * np.linspace(0, 1, n))
        pts_x.append(xs)
        pts_y.append(ys)
        pts_w.append(taper)
        if depth < 2:
            for _ in range(rng.integers(0, 4 - depth)):
                k = rng.integers(n // 5, n)
                arm(xs[k], ys[k], angs[k] + rng.choice((-1, 1)) * rng.uniform(0.3, 0.9),
                    (length * (n - k) / n) * rng.uniform(0.4, 0.9), taper[k] * 0.8, depth + 1)

    base = rng.uniform(0, 2 * np.pi)
    for i in range(n_arms):
        arm(cx, cy, base + 2 * np.pi * i / n_arms + rng.normal(0, 0.25), reach * rng.uniform(0.5, 1.0),
            1.0, 0)
    px = (np.concatenate(pts_x) + 0.5) * size - 0.5
    py = (np.concatenate(pts_y) + 0.5) * size - 0.5
    dens = _splat(px, py, np.concatenate(pts_w), size)
    troughs = _blur(dens, rng.uniform(0.5, 1.1) * size / 64)
    troughs = np.tanh(troughs / 0.6)
    fans = _blur(dens, rng.uniform(1.5, 3.0) * size / 64)
    fans = np.tanh(fans / 1.5)
    r = np.sqrt((x - cx) ** 2 + (y - cy) ** 2)
    centre = np.exp(-((r / rng.uniform(0.02, 0.05)) ** 2))
    return np.maximum(troughs, centre), fans


def _ejecta_rays(rng: Rng, x: Arr, y: Arr, cx: float, cy: float, radius: float) -> Arr:
    """Albedo of a fresh impact's ejecta: continuous blanket plus radial rays.  In [0, 1]."""
    r = np.sqrt((x - cx) ** 2 + (y - cy) ** 2)
    th = np.arctan2(y - cy, x - cx)
    rays = np.zeros_like(x)
    for _ in range(rng.integers(8, 26)):
        a = rng.uniform(-np.pi, np.pi)
        width = rng.uniform(0.02, 0.1)
        length = rng.uniform(0.12, 0.5)
        d = np.angle(np.exp(1j * (th - a)))
        rays = np.maximum(rays, rng.uniform(0.4, 1.0) * np.exp(-((d / width) ** 2)) * np.exp(-r / length))
    blanket = np.exp(-((r / (radius * rng.uniform(1.8, 3.5))) ** 2))
    return np.clip(np.maximum(rays * _smoothstep(r / (1.2 * radius)), blanket), 0.0, 1.0)


# --------------------------------------------------------------------------- rendering


def _hillshade(h: np.ndarray, az: float, el: float, size: int) -> np.ndarray:
    """Lambertian shading of height ``h`` (units of image width) with cast shadows, in [0, 1]."""
    hp = h * size  # heights in pixels, so gradients are slopes
    gy, gx = np.gradient(hp)
    lx, ly, lz = np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)
    lam = (-gx * lx - gy * ly + lz) / np.sqrt(1.0 + gx * gx + gy * gy)
    lam = np.clip(lam, 0.0, None)
    # cast shadows: march towards the sun; a pixel is shadowed when terrain rises above the sun line
    tan_el = np.tan(el)
    horizon = np.full_like(hp, -np.inf)
    dxu, dyu = np.cos(az), np.sin(az)
    for k in range(1, max(4, size // 4)):
        dx, dy = int(round(k * dxu)), int(round(k * dyu))
        if abs(dx) >= size or abs(dy) >= size:
            break
        shifted = np.full_like(hp, -np.inf)
        ys = slice(max(0, -dy), size - max(0, dy))
        xs = slice(max(0, -dx), size - max(0, dx))
        yt = slice(max(0, dy), size - max(0, -dy))
        xt = slice(max(0, dx), size - max(0, -dx))
        shifted[ys, xs] = hp[yt, xt]
        np.maximum(horizon, shifted - k * tan_el, out=horizon)
    lit = 1.0 - _smoothstep((horizon - hp) / 0.6 + 0.5)
    return lam * lit


def _landform(cls: str, rng: np.random.Generator, x: np.ndarray, y: np.ndarray, size: int, h: np.ndarray,
              albedo: np.ndarray, n_bg: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The class's own relief and albedo on the base terrain, and how many background craters it keeps."""
    if cls == "other":
        mode = rng.integers(0, 4)
        if mode == 1:  # layered bedrock: albedo banding along the height contours
            h += rng.uniform(0.01, 0.03) * _fractal(rng, size, 3.5)
            albedo *= 1.0 + rng.uniform(0.05, 0.2) * np.sin(2 * np.pi * h / rng.uniform(0.004, 0.012))
        elif mode == 2:  # rough, knobby terrain
            h += rng.uniform(0.006, 0.02) * _fractal(rng, size, rng.uniform(2.0, 2.6))
        elif mode == 3:  # mottled dust / bright patches
            albedo *= 1.0 + rng.uniform(0.1, 0.3) * np.tanh(2 * _fractal(rng, size, 3.0))
        n_bg += rng.uniform(0.0, 4.0)
    elif cls == "crater":
        radius = float(_powerlaw(rng, 0.13, 0.42, slope=1.0))
        cx, cy = rng.normal(0, 0.06, 2)
        fresh = rng.uniform(0.35, 1.0)
        floor = rng.uniform(0.0, 0.6) if rng.random() < 0.4 else 0.0
        hh, rho = _crater(x, y, cx, cy, radius, fresh, rng, floor)
        h = h + hh
        if rng.random() < 0.4:  # dark sand or bright dust pooled on the floor
            albedo *= 1.0 + rng.uniform(-0.3, 0.15) * _smoothstep((0.8 - rho) / 0.3)
    elif cls in ("dark dune", "bright dune"):
        bright = cls == "bright dune"
        hh, mask = _dunes(rng, x, y, size, bright)
        h = 0.4 * h + hh
        ratio = rng.uniform(1.05, 1.45) if bright else rng.uniform(0.35, 0.7)
        albedo *= 1.0 + (ratio - 1.0) * mask
        n_bg *= 0.3
    elif cls == "slope streak":
        tilt, dark = _slope_streaks(rng, x, y, size)
        h = 0.5 * h + tilt
        albedo = 1.0 + 0.5 * (albedo - 1.0)  # dust mantle: even albedo
        albedo *= 1.0 - rng.uniform(0.22, 0.5) * dark
        n_bg *= 0.5
    elif cls == "impact ejecta":
        radius = float(_powerlaw(rng, 0.03, 0.09))
        cx, cy = rng.normal(0, 0.05, 2)
        hh, _ = _crater(x, y, cx, cy, radius, rng.uniform(0.8, 1.0), rng)
        h = h + hh
        albedo *= 1.0 + rng.uniform(0.4, 1.0) * _ejecta_rays(rng, x, y, cx, cy, radius)
    elif cls == "swiss cheese":
        hh, pit = _swiss_cheese(rng, x, y, size)
        h = 0.3 * h + hh
        albedo = 1.0 + 0.3 * (albedo - 1.0)  # smooth bright ice
        albedo *= 1.0 - rng.uniform(0.05, 0.35) * pit
        n_bg = 0.0
    elif cls == "spider":
        troughs, fans = _spider(rng, x, y, size)
        h = 0.4 * h - rng.uniform(0.004, 0.012) * troughs
        albedo *= (1.0 - rng.uniform(0.15, 0.5) * fans) * (1.0 - rng.uniform(0.1, 0.35) * troughs)
        n_bg *= 0.2
    return h, albedo, n_bg


def _observe(rng: np.random.Generator, h: np.ndarray, albedo: np.ndarray, size: int) -> np.ndarray:
    """Terrain seen from orbit: lit by a random sun, stretched as a browse product, through optics and sensor."""
    # sky light fills shadows
    az = rng.uniform(0, 2 * np.pi)
    el = np.deg2rad(rng.uniform(15.0, 65.0))
    sky = rng.uniform(0.15, 0.35)
    img = np.clip(albedo, 0.02, None) * (sky + (1.0 - sky) * _hillshade(h, az, el, size) / np.sin(el))

    # browse-product stretch, optics and sensor
    img = (img - img.mean()) / (img.std() + 1e-6)
    img = rng.uniform(0.42, 0.58) + rng.uniform(0.11, 0.2) * img
    img = _blur(img, rng.uniform(0.3, 0.9) * size / 64)
    shot = rng.uniform(0.0, 0.03)
    read = rng.uniform(0.005, 0.03)
    img = img + rng.standard_normal(img.shape) * (read + shot * np.sqrt(np.clip(img, 0.0, 1.0)))
    if rng.random() < 0.2:  # detector column (TDI line) striping
        img = img + rng.normal(0, 0.01) * rng.standard_normal(size)[None, :]
    return np.clip(img, 0.0, 1.0)


def render(image_seed: int, size: int = 64) -> tuple[np.ndarray, int]:
    """One image (float in [0, 1], size x size) and its label, from its own seed (label = seed % 8)."""
    label = int(image_seed % len(CLASSES))
    rng = np.random.default_rng([GENERATOR_VERSION, int(image_seed)])
    x, y = _grid(size)
    cls = CLASSES[label]

    # base terrain: fractal height and albedo
    rough = rng.uniform(0.002, 0.012)
    h = rough * _fractal(rng, size, rng.uniform(2.8, 4.0))
    albedo = 1.0 + rng.uniform(0.03, 0.15) * _fractal(rng, size, rng.uniform(2.5, 3.5))
    n_bg = rng.uniform(0.0, 5.0)

    h, albedo, n_bg = _landform(cls, rng, x, y, size, h, albedo, n_bg)
    if n_bg > 0:
        _background_craters(rng, x, y, size, h, n_bg)
    return _observe(rng, h, albedo, size), label


def generate(n: int, *, seed: int, size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """``n`` images from seeds ``seed .. seed + n - 1``: (uint8 (n, size, size), int64 labels (n,)).

    Labels cycle through the 8 classes, so classes are balanced (exactly when ``8 | n``).
    """
    if n < 0 or size < 16:
        raise ValueError(f"need n >= 0 and size >= 16, got n={n}, size={size}")
    images = np.empty((n, size, size), dtype=np.uint8)
    labels = np.empty(n, dtype=np.int64)
    for i in range(n):
        img, lab = render(seed + i, size)
        images[i] = np.round(img * 255.0).astype(np.uint8)
        labels[i] = lab
    return images, labels


def contact_sheet(path: str | Path, per_class: int = 6, seed: int = 0, size: int = 64) -> Path:
    """Write a PNG grid, one row per class, so a person can judge whether the classes look right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    images, labels = generate(per_class * len(CLASSES), seed=seed - seed % len(CLASSES), size=size)
    fig, axes = plt.subplots(len(CLASSES), per_class, figsize=(per_class * 1.3 + 0.6, len(CLASSES) * 1.4),
                             squeeze=False)
    for c, name in enumerate(CLASSES):
        row = images[labels == c]
        for j in range(per_class):
            ax = axes[c, j]
            ax.imshow(row[j], cmap="gray", vmin=0, vmax=255, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(name, fontsize=8)
    fig.suptitle(f"SYNTHETIC Mars-like terrain (tasknet_edge.data.terrain v{GENERATOR_VERSION}), HiRISE v3 classes",
                 fontsize=8)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


if __name__ == "__main__":  # python -m tasknet_edge.data.terrain [sheet.png]: look at the classes
    import sys

    print(contact_sheet(sys.argv[1] if len(sys.argv) > 1 else "terrain_contact_sheet.png"))


# Synthetic split sizes (multiples of 8: exactly balanced), chosen so pretraining fits 2 CPU cores.
SPLIT_SIZES = {"train": 6400, "valid": 800, "test": 1600}


def cache_dir() -> Path:
    """``$TASKNET_HOME/cache``, else ``~/.cache/tasknet-edge/cache`` (where generated data sets are kept)."""
    home = os.environ.get("TASKNET_HOME") or str(Path.home() / ".cache" / "tasknet-edge")
    return Path(home) / "cache"


def to_input(images: np.ndarray) -> np.ndarray:
    """uint8 (N, H, W) grayscale -> float32 (N, 3, H, W) in [0, 1], the task net's input."""
    x = images.astype(np.float32) / np.float32(255.0)
    return np.ascontiguousarray(np.repeat(x[:, None], 3, axis=1))


def synthetic_arrays(size: int = 64, sizes: dict[str, int] | None = None,
                     cache: Path | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Generated (uint8 images, labels) per split, cached as one .npz keyed by the generator config.

    Generation takes ~30 s, so it happens once; the file is written atomically and regenerated
    if it is unreadable or does not match the expected shapes.
    """
    sizes = dict(sizes or SPLIT_SIZES)
    key = config_hash(size)[:16]
    tag = "-".join(f"{k}{v}" for k, v in sorted(sizes.items()))
    path = (cache or cache_dir()) / f"terrain-v{GENERATOR_VERSION}-{size}px-{tag}-{key}.npz"
    if path.exists():
        try:
            with np.load(path) as f:
                out = {s: (f[f"{s}_x"], f[f"{s}_y"]) for s in sizes}
            if all(out[s][0].shape == (n, size, size) and out[s][0].dtype == np.uint8 and len(out[s][1]) == n
                   for s, n in sizes.items()):
                return out
        except (OSError, KeyError, ValueError, *decode_errors()):
            pass  # a damaged or truncated cache file: generate again
    out = {s: generate(n, seed=SPLIT_SEEDS[s], size=size) for s, n in sizes.items()}
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **{f"{s}_{k}": a for s, (x, y) in out.items() for k, a in (("x", x), ("y", y))})
    return out
