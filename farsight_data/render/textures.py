"""Procedural, tileable image textures with real detail (noise, bricks, windows, tiles).

Textures are drawn from an explicit generator so the same seed gives the same pixels. They tile
because the noise is made periodic (filtered white noise in the Fourier domain), and the pattern
(bricks, windows) has a whole number of repeats per tile, so repeating UVs show no seams. The
detail is there so that feature matchers find points when SfM is run on videos of these cities.
"""

from __future__ import annotations

import numpy as np


def fractal_noise(rng: np.random.Generator, shape: tuple[int, int], beta: float = 2.0) -> np.ndarray:
    """Periodic 1/f^beta noise in [0, 1], (H, W) float32."""
    h, w = shape
    white = rng.standard_normal((h, w))
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    f = np.sqrt(fx**2 + fy**2)
    f[0, 0] = 1.0
    spectrum = np.fft.rfft2(white) / f ** (beta / 2.0)
    spectrum[0, 0] = 0.0
    n = np.fft.irfft2(spectrum, s=(h, w))
    n = (n - n.min()) / max(n.max() - n.min(), 1e-12)
    return n.astype(np.float32)


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0, 0, 255).astype(np.uint8)


def _tint(base: tuple[float, float, float], shade: np.ndarray, amount: float) -> np.ndarray:
    """RGB image: `base` colour (0..1) modulated by `shade` (0..1) with relative strength `amount`."""
    b = np.asarray(base, dtype=np.float32)[None, None, :]
    return b * (1.0 - amount + 2.0 * amount * shade[..., None])


def asphalt(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    n = 0.6 * fractal_noise(rng, (size, size), 1.2) + 0.4 * rng.random((size, size), dtype=np.float32)
    img = _tint((0.30, 0.30, 0.31), n, 0.35)
    cracks = fractal_noise(rng, (size, size), 2.6)
    img[np.abs(cracks - 0.5) < 0.006] *= 0.55
    return _to_uint8(img)


def paving(rng: np.random.Generator, size: int = 256, tiles: int = 8, base=(0.66, 0.64, 0.60)) -> np.ndarray:
    """Square paving slabs, `tiles` per side, each with its own shade, grey joints."""
    n = fractal_noise(rng, (size, size), 1.5)
    slab = rng.random((tiles, tiles)).astype(np.float32)
    per = size // tiles
    slab_img = np.kron(slab, np.ones((per, per), dtype=np.float32))
    img = _tint(base, 0.5 * n + 0.5 * slab_img, 0.18)
    coords = np.arange(size) % per
    joint = (coords[:, None] < 2) | (coords[None, :] < 2)
    img[joint] = np.asarray(base) * 0.55
    return _to_uint8(img)


def grass(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    coarse = fractal_noise(rng, (size, size), 2.2)
    fine = rng.random((size, size), dtype=np.float32)
    img = _tint((0.30, 0.52, 0.20), 0.6 * coarse + 0.4 * fine, 0.35)
    img[..., 0] += 0.10 * (coarse - 0.5)
    return _to_uint8(img)


def gravel_roof(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    n = 0.5 * fractal_noise(rng, (size, size), 1.0) + 0.5 * rng.random((size, size), dtype=np.float32)
    img = _tint((0.42, 0.41, 0.40), n, 0.3)
    per = size // 4
    seams = (np.arange(size) % per) < 2
    img[seams, :] *= 0.7
    return _to_uint8(img)


def _windows(
    img: np.ndarray,
    rng: np.random.Generator,
    floors: int,
    bays: int,
    frac_w: float,
    frac_h: float,
    glass=(0.18, 0.24, 0.32),
    frame=(0.85, 0.85, 0.82),
) -> np.ndarray:
    """Paint a floors x bays grid of framed windows with varied interior light onto `img` in place."""
    h, w, _ = img.shape
    fh, bw = h // floors, w // bays
    ww, wh = int(bw * frac_w), int(fh * frac_h)
    x_off, y_off = (bw - ww) // 2, (fh - wh) // 2
    glass_noise = fractal_noise(rng, (h, w), 1.8)
    for f in range(floors):
        for b in range(bays):
            y0, x0 = f * fh + y_off, b * bw + x_off
            lit = rng.random() < 0.25
            colour = np.array((0.75, 0.68, 0.45) if lit else glass, dtype=np.float32) * (
                0.8 + 0.4 * rng.random()
            )
            img[y0 - 2 : y0 + wh + 2, x0 - 2 : x0 + ww + 2] = frame
            g = colour[None, None, :] * (0.75 + 0.5 * glass_noise[y0 : y0 + wh, x0 : x0 + ww, None])
            img[y0 : y0 + wh, x0 : x0 + ww] = g
            # mullion and sill
            img[y0 : y0 + wh, x0 + ww // 2 - 1 : x0 + ww // 2 + 1] = frame
            img[y0 + wh : y0 + wh + 3, x0 - 3 : x0 + ww + 3] = np.asarray(frame) * 0.8
    return img


def brick_facade(rng: np.random.Generator, size: int = 512, floors: int = 4, bays: int = 4) -> np.ndarray:
    """Red-brown bricks with mortar and framed windows; one tile spans `floors` x `bays` windows."""
    h = w = size
    base = np.array((0.55, 0.27, 0.18)) * (0.8 + 0.4 * rng.random(3))
    rows, per_row = 96, 32
    bh, bw = h / rows, w / per_row
    y = np.arange(h)[:, None]
    x = np.arange(w)[None, :]
    row = np.floor(y / bh).astype(int)
    shift = (row % 2) * (bw / 2)
    col = np.floor((x + shift) / bw).astype(int) % per_row
    brick_shade = rng.random((rows, per_row)).astype(np.float32)
    shade = brick_shade[row % rows, col]
    img = _tint(tuple(base), 0.6 * shade + 0.4 * fractal_noise(rng, (h, w), 1.4), 0.25)
    mortar = ((y % bh) < 1.2) | (((x + shift) % bw) < 1.2)
    img[np.broadcast_to(mortar, (h, w))] = (0.72, 0.70, 0.66)
    return _to_uint8(_windows(img, rng, floors, bays, 0.45, 0.55))


def concrete_facade(rng: np.random.Generator, size: int = 512, floors: int = 4, bays: int = 4) -> np.ndarray:
    base = np.array((0.72, 0.70, 0.66)) * (0.85 + 0.2 * rng.random()) * (0.96 + 0.08 * rng.random(3))
    img = _tint(tuple(base), fractal_noise(rng, (size, size), 1.6), 0.2)
    stains = fractal_noise(rng, (size, size), 2.8)
    img *= (0.85 + 0.15 * stains)[..., None]
    fh = size // floors
    bands = (np.arange(size) % fh) < fh // 8
    img[bands] *= 0.85
    return _to_uint8(
        _windows(img, rng, floors, bays, 0.6, 0.5, glass=(0.20, 0.22, 0.26), frame=(0.5, 0.5, 0.5))
    )


def glass_facade(rng: np.random.Generator, size: int = 512, floors: int = 4, bays: int = 4) -> np.ndarray:
    """Curtain wall: blue-green panes with reflections, dark mullions."""
    tint = np.array((0.25, 0.38, 0.48)) * (0.8 + 0.4 * rng.random(3))
    refl = fractal_noise(rng, (size, size), 2.4)
    grad = np.linspace(1.15, 0.75, size, dtype=np.float32)[:, None]
    img = tint[None, None, :] * (0.6 + 0.6 * refl[..., None]) * grad[..., None]
    panes = rng.random((floors * 2, bays * 3)).astype(np.float32)
    pane_img = np.kron(panes, np.ones((size // (floors * 2), size // (bays * 3) + 1), dtype=np.float32))
    img *= (0.85 + 0.3 * pane_img[:size, :size])[..., None]
    fh, bw = size // (floors * 2), size // (bays * 3)
    y = np.arange(size)
    img[(y % fh) < 3] = (0.15, 0.16, 0.18)
    img[:, (y % bw) < 3] = (0.15, 0.16, 0.18)
    return _to_uint8(img)


def plaster_facade(rng: np.random.Generator, size: int = 512, floors: int = 2, bays: int = 3) -> np.ndarray:
    """Painted render for low houses, with windows and a dark plinth."""
    palette = [(0.90, 0.86, 0.74), (0.82, 0.88, 0.86), (0.92, 0.80, 0.70), (0.85, 0.85, 0.88)]
    base = palette[int(rng.integers(len(palette)))]
    img = _tint(base, fractal_noise(rng, (size, size), 1.9), 0.15)
    img = _windows(img, rng, floors, bays, 0.35, 0.45, frame=(0.95, 0.95, 0.95))
    img[-size // 20 :] = (0.35, 0.33, 0.30)
    return _to_uint8(img)


def leaves(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    coarse = fractal_noise(rng, (size, size), 1.8)
    fine = rng.random((size, size), dtype=np.float32)
    base = np.array((0.20, 0.42, 0.15)) * (0.8 + 0.4 * rng.random(3))
    img = _tint(tuple(base), 0.5 * coarse + 0.5 * fine, 0.45)
    return _to_uint8(img)


def bark(rng: np.random.Generator, size: int = 128) -> np.ndarray:
    n = fractal_noise(rng, (size, size), 1.2)
    streaks = np.repeat(rng.random((1, size)).astype(np.float32), size, axis=0)
    img = _tint((0.35, 0.25, 0.17), 0.5 * n + 0.5 * streaks, 0.35)
    return _to_uint8(img)


def swatches(colours: np.ndarray, rng: np.random.Generator, per: int = 16) -> np.ndarray:
    """A 1-row atlas of solid colour swatches with a little noise (for cars and street furniture)."""
    n = len(colours)
    img = np.repeat(np.repeat(colours[None, :, :], per, axis=0), per, axis=1).astype(np.float32)
    img *= 0.9 + 0.2 * rng.random(img.shape[:2], dtype=np.float32)[..., None]
    return _to_uint8(img.reshape(per, n * per, 3))


def water(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """Dark green-blue water with long ripples (stretched noise) and a few bright glints."""
    ripples = fractal_noise(rng, (size // 8, size), 1.6)
    ripples = np.repeat(ripples, 8, axis=0)
    img = _tint((0.16, 0.26, 0.30), 0.7 * ripples + 0.3 * fractal_noise(rng, (size, size), 2.4), 0.35)
    glint = rng.random((size, size), dtype=np.float32) > 0.995
    img[glint] = (0.75, 0.80, 0.82)
    return _to_uint8(img)


def roof_tiles(rng: np.random.Generator, size: int = 256, rows: int = 16) -> np.ndarray:
    """Terracotta or slate roof tiles: rows of overlapping tiles, each with its own shade."""
    base = ((0.55, 0.24, 0.16), (0.30, 0.30, 0.33), (0.45, 0.30, 0.22))[int(rng.integers(3))]
    per = size // rows
    shade = np.kron(rng.random((rows, rows * 2)).astype(np.float32), np.ones((per, per // 2), np.float32))
    img = _tint(base, 0.6 * shade + 0.4 * fractal_noise(rng, (size, size), 1.5), 0.25)
    img[(np.arange(size) % per) > per - 3] *= 0.6  # the shadow line under each row
    return _to_uint8(img)
