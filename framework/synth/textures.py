"""Procedural textures (uint8 RGB images) for objects, tables, walls and backgrounds.

Each function draws from the numpy Generator it is given, so a texture is a
pure function of the generator's state. Labels carry text-like glyphs (OpenCV
Hershey fonts), stripes and a logo placed once, so that a symmetric shape
wearing one has a single pose that matches it and enough corners for
feature-point matching.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = [
    "value_noise",
    "noise_texture",
    "wood",
    "tiles",
    "fabric",
    "random_surface",
    "label",
    "box_atlas",
    "noise_vertex_colors",
    "random_color",
]

_LETTERS = np.array(list("ABCDEFGHKLMNOPRSTUVWXYZ0123456789"))


def random_color(rng: np.random.Generator, lo: int = 30, hi: int = 230, hue: int | None = None) -> np.ndarray:
    """(3,) uint8 colour, saturated enough to tell objects apart; ``hue`` (0..179, OpenCV's) fixes the hue."""
    h = rng.integers(0, 180) if hue is None else hue % 180
    hsv = np.array([[[h, rng.integers(120, 256), rng.integers(lo + 40, hi + 1)]]], np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0]


def value_noise(shape: tuple[int, int], rng: np.random.Generator, octaves: int = 4, base: int = 4) -> np.ndarray:
    """(h, w) float32 fractal value noise in [0, 1]: random grids upsampled and summed."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    total = 0.0
    for k in range(octaves):
        cells = base * 2**k
        grid = rng.random((cells + 1, cells + 1)).astype(np.float32)
        out += cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC) / 2**k
        total += 1.0 / 2**k
    out /= total
    lo, hi = float(out.min()), float(out.max())
    return (out - lo) / max(hi - lo, 1e-6)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    t = t[..., None]
    return np.clip(a * (1 - t) + b * t, 0, 255).astype(np.uint8)


def noise_texture(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Two random colours blended by fractal noise."""
    a, b = random_color(rng).astype(np.float32), random_color(rng).astype(np.float32)
    return _mix(a, b, value_noise(shape, rng, 5, int(rng.integers(2, 8))))


def wood(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Wood-like grain: long stretched streaks of noise in brown tones, and a few rings."""
    h, w = shape
    streaks = cv2.resize(rng.random((h // 2, 6)).astype(np.float32), (w, h), interpolation=cv2.INTER_CUBIC)
    warp = value_noise(shape, rng, 3, 2)
    y = np.mgrid[0:h, 0:w][0].astype(np.float32) / h
    rings = 0.5 + 0.5 * np.sin((y + 0.15 * warp) * float(rng.uniform(12, 30)) * np.pi)
    t = np.clip(0.55 * streaks + 0.45 * rings, 0, 1)
    light = np.array([rng.uniform(170, 220), rng.uniform(120, 160), rng.uniform(70, 100)], np.float32)
    dark = light * float(rng.uniform(0.6, 0.8))
    return _mix(dark, light, t)


def tiles(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """Square tiles or a checkerboard with grout lines and a little noise."""
    h, w = shape
    cell = int(rng.integers(24, 96))
    y, x = np.mgrid[0:h, 0:w]
    checker = ((x // cell + y // cell) % 2).astype(np.float32)
    a, b = random_color(rng).astype(np.float32), random_color(rng).astype(np.float32)
    img = _mix(a, b, checker * float(rng.uniform(0.2, 1.0)))
    grout = ((x % cell) < 2) | ((y % cell) < 2)
    img[grout] = (img[grout] * 0.4).astype(np.uint8)
    noise = (value_noise(shape, rng, 4, 8) - 0.5) * 30
    return np.clip(img + noise[..., None], 0, 255).astype(np.uint8)


def fabric(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A woven look: crossed sinusoids over one colour."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    f = float(rng.uniform(0.3, 0.9))
    weave = 0.5 + 0.25 * np.sin(x * f) + 0.25 * np.sin(y * f)
    base = random_color(rng).astype(np.float32)
    return np.clip(base * (0.6 + 0.5 * weave[..., None]), 0, 255).astype(np.uint8)


def random_surface(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """One of the surface textures above, chosen by ``rng``."""
    kinds = (noise_texture, wood, tiles, fabric)
    return kinds[int(rng.integers(len(kinds)))](shape, rng)


def _text_lines(img: np.ndarray, rng: np.random.Generator, box: tuple[int, int, int, int], color) -> None:
    """Rows of random 'words' (Hershey glyphs) inside box (x0, y0, x1, y1), in place."""
    x0, y0, x1, y1 = box
    scale = float(rng.uniform(0.5, 1.1)) * img.shape[0] / 512
    thick = max(1, int(round(scale * 2)))
    (tw, th), base = cv2.getTextSize("M", cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    y = y0 + th + 2
    while y < y1:
        x = x0
        while x < x1 - tw * 3:
            word = "".join(rng.choice(_LETTERS, int(rng.integers(2, 7))))
            cv2.putText(img, word, (int(x), int(y)), cv2.FONT_HERSHEY_SIMPLEX, scale, tuple(int(c) for c in color),
                        thick, cv2.LINE_AA)
            x += cv2.getTextSize(word + " ", cv2.FONT_HERSHEY_SIMPLEX, scale, thick)[0][0]
        y += int((th + base) * rng.uniform(1.4, 2.0))


def _logo(img: np.ndarray, rng: np.random.Generator, centre: tuple[int, int], size: int) -> None:
    """A one-off emblem: a star polygon over a disc, with a letter (in place)."""
    c1, c2 = random_color(rng), random_color(rng)
    cx, cy = centre
    cv2.circle(img, (cx, cy), size, tuple(int(c) for c in c1), -1, cv2.LINE_AA)
    n = int(rng.integers(5, 9))
    a = np.arange(2 * n) * np.pi / n + float(rng.uniform(0, np.pi))
    r = np.where(np.arange(2 * n) % 2 == 0, size * 0.9, size * 0.45)
    pts = np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a)]).astype(np.int32)
    cv2.fillPoly(img, [pts], tuple(int(c) for c in c2), cv2.LINE_AA)
    letter = str(rng.choice(_LETTERS[:20]))
    cv2.putText(img, letter, (cx - size // 3, cy + size // 3), cv2.FONT_HERSHEY_DUPLEX, size / 40.0,
                (255, 255, 255), max(1, size // 15), cv2.LINE_AA)


def label(shape: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """A product label (h, w): coloured bands, one logo, text blocks; asymmetric along its width.

    Wrapped around a can (u = angle), every rotation about the axis but the
    identity moves the logo, so the label breaks the shape's symmetry.
    """
    h, w = shape
    img = np.empty((h, w, 3), np.uint8)
    img[:] = random_color(rng)
    band = random_color(rng)
    y = 0
    while y < h:  # horizontal bands of varying height
        bh = int(rng.integers(h // 16, h // 5))
        if rng.random() < 0.4:
            img[y : y + bh] = band
        y += bh + int(rng.integers(h // 16, h // 4))
    # A coloured panel holding the logo, one per label.
    px = int(rng.integers(0, w // 2))
    panel = random_color(rng)
    img[h // 6 : 5 * h // 6, px : px + w // 3] = panel
    _logo(img, rng, (px + w // 6, h // 2), int(min(h, w // 3) * 0.3))
    ink = (20, 20, 20) if panel.mean() > 110 else (240, 240, 240)
    _text_lines(img, rng, (px + w // 3 + 10, h // 8, w - 10, 7 * h // 8), (20, 20, 20) if img[0, -1].mean() > 110
                else (235, 235, 235))
    _text_lines(img, rng, (px + 8, 3 * h // 4, px + w // 3 - 8, 5 * h // 6), ink)
    return img


def box_atlas(cell: int, rng: np.random.Generator, plain_color: np.ndarray | None = None) -> np.ndarray:
    """A 3 x 2 atlas of box faces (height 2 cell, width 3 cell) for :func:`textured_box`.

    Every face gets its own label (so that no rotation of the box maps the print
    onto itself); with ``plain_color`` every face is that colour with mild noise
    instead (the texture then keeps the box's symmetries).
    """
    atlas = np.zeros((2 * cell, 3 * cell, 3), np.uint8)
    for row in range(2):
        for col in range(3):
            if plain_color is None:
                face = label((cell, cell), rng)
            else:
                noise = (value_noise((cell, cell), rng, 3, 4) - 0.5) * 24
                face = np.clip(np.asarray(plain_color, np.float32) + noise[..., None], 0, 255).astype(np.uint8)
            atlas[row * cell : (row + 1) * cell, col * cell : (col + 1) * cell] = face
    return atlas


def noise_vertex_colors(vertices: np.ndarray, rng: np.random.Generator, colors: int = 2,
                        cells: int = 4, palette: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) uint8 vertex colours: colours blended by 3-D value noise over the mesh's box.

    ``palette`` (K, 3) gives the colours (K >= 1); by default ``colors`` random ones.
    """
    from scipy.ndimage import map_coordinates

    v = np.asarray(vertices, np.float64)
    if palette is None:
        palette = np.stack([random_color(rng) for _ in range(colors)])
    palette = np.asarray(palette, np.float32)
    if len(palette) == 1:
        return np.tile(palette[0].astype(np.uint8), (len(v), 1))
    lo, hi = v.min(0), v.max(0)
    coords = ((v - lo) / np.maximum(hi - lo, 1e-9) * cells).T
    grid = rng.random((cells + 1,) * 3)
    t = map_coordinates(grid, coords, order=1, mode="nearest")
    t = np.clip((t - 0.5) * 3 + 0.5, 0, 1)  # sharpen into patches
    pos = t * (len(palette) - 1)
    i0 = np.floor(pos).astype(int).clip(0, len(palette) - 2)
    frac = (pos - i0)[:, None]
    out = palette[i0] * (1 - frac) + palette[i0 + 1] * frac
    return np.clip(out, 0, 255).astype(np.uint8)
