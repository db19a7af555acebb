"""Procedural textures for the synthetic renderer: PV modules (cells, busbars, aluminium frame),
whole benches laid out in their own plane coordinates, and tileable ground (grass, gravel, soil).

All textures are BGR uint8. Texture pixel centres sit on a regular grid whose first and last
centres lie exactly on the textured object's edges (``n_px = round(extent / texel) + 1``), so a
warp with ``BORDER_TRANSPARENT`` reproduces the object's outline without half-texel bias.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Base colours (BGR). Light = polycrystalline blue with white backsheet showing between cells;
# dark = black monocrystalline with dark backsheet and faint busbars.
MODULE_STYLES: dict[str, dict] = {
    "light": {"cell": (150, 98, 52), "cell_var": 14.0, "backsheet": (215, 215, 212), "busbar": (190, 190, 195)},
    "dark": {"cell": (48, 38, 34), "cell_var": 6.0, "backsheet": (40, 36, 34), "busbar": (95, 95, 100)},
    "default": {"cell": (120, 80, 45), "cell_var": 12.0, "backsheet": (200, 200, 200), "busbar": (170, 170, 175)},
}
FRAME_BGR = (205, 208, 212)  # anodised aluminium frame
GAP_BGR = (30, 30, 32)  # inter-module gap: rails and shadowed ground seen through the slit
FRAME_WIDTH_M = 0.035
GROUND_KINDS = ("grass", "gravel", "soil")


@dataclass(frozen=True, slots=True)
class ModuleRect:
    """A module's footprint in bench-plane coordinates [m]: s along the bench, t down the slope."""

    s0_m: float
    t0_m: float
    s1_m: float
    t1_m: float
    portrait: bool


def _module_cells(portrait: bool) -> tuple[int, int]:
    """(cells across the width, cells along the height) of a 60-cell module."""
    return (6, 10) if portrait else (10, 6)


def paint_module(img: np.ndarray, x0: float, y0: float, x1: float, y1: float, texel_m: float,
                 style: dict, portrait: bool, rng: np.random.Generator) -> None:
    """Paint one module into `img` (bench texture) in texel coordinates (edges at x0..x1, y0..y1).

    Parameters
    ----------
    img : (H, W, 3) uint8 bench texture, modified in place
    x0, y0, x1, y1 : module edges in texel coordinates (texel centres at integers)
    texel_m : texel size [m]
    style : entry of MODULE_STYLES
    portrait : long side along the slope
    rng : per-module colour variation
    """
    h_img, w_img = img.shape[:2]
    # texels touched by the module (texel i covers [i - 0.5, i + 0.5]); edge texels are blended by
    # their coverage so the edge position is sub-texel exact
    xa, xb = max(int(np.floor(x0 + 0.5)), 0), min(int(np.ceil(x1 - 0.5)), w_img - 1)
    ya, yb = max(int(np.floor(y0 + 0.5)), 0), min(int(np.ceil(y1 - 0.5)), h_img - 1)
    if xb < xa or yb < ya:
        return
    xs = np.arange(xa, xb + 1, dtype=np.float32)
    ys = np.arange(ya, yb + 1, dtype=np.float32)
    fw = FRAME_WIDTH_M / texel_m
    nx, ny = _module_cells(portrait)
    inner_x0, inner_x1, inner_y0, inner_y1 = x0 + fw, x1 - fw, y0 + fw, y1 - fw
    cw = (inner_x1 - inner_x0) / nx
    ch = (inner_y1 - inner_y0) / ny
    gap = max(0.003 / texel_m, 0.35)  # backsheet between cells, ~3 mm
    # cell index and position within cell
    cx = (xs - inner_x0) / cw
    cy = (ys - inner_y0) / ch
    in_x = (cx >= 0) & (cx < nx)
    in_y = (cy >= 0) & (cy < ny)
    fx = (cx - np.floor(cx)) * cw
    fy = (cy - np.floor(cy)) * ch
    cell_x = in_x & (fx > gap * 0.5) & (fx < cw - gap * 0.5)
    cell_y = in_y & (fy > gap * 0.5) & (fy < ch - gap * 0.5)
    block = np.empty((ys.size, xs.size, 3), np.float32)
    block[:] = style["backsheet"]
    cell_mask = cell_y[:, None] & cell_x[None, :]
    # per-cell colour variation (crystal grains for light modules)
    ix = np.clip(np.floor(cx).astype(int), 0, nx - 1)
    iy = np.clip(np.floor(cy).astype(int), 0, ny - 1)
    cell_tint = rng.normal(0.0, style["cell_var"], size=(ny, nx)).astype(np.float32)
    tint = cell_tint[iy][:, ix]
    base = np.asarray(style["cell"], np.float32)
    cells = base[None, None, :] + tint[..., None]
    block[cell_mask] = cells[cell_mask]
    # busbars: 3 thin lines per cell along the long module direction
    bus_w = max(0.0015 / texel_m, 0.25)
    if portrait:
        pos = fx / cw
        on_bus = np.zeros_like(pos, bool)
        for p in (0.25, 0.5, 0.75):
            on_bus |= np.abs(pos - p) * cw < bus_w
        bus = cell_mask & on_bus[None, :]
    else:
        pos = fy / ch
        on_bus = np.zeros_like(pos, bool)
        for p in (0.25, 0.5, 0.75):
            on_bus |= np.abs(pos - p) * ch < bus_w
        bus = cell_mask & on_bus[:, None]
    block[bus] = style["busbar"]
    # aluminium frame
    frame_x = (xs < inner_x0) | (xs > inner_x1)
    frame_y = (ys < inner_y0) | (ys > inner_y1)
    frame = frame_y[:, None] | frame_x[None, :]
    block[frame] = FRAME_BGR
    cov_x = np.clip(np.minimum(xs + 0.5 - x0, x1 - (xs - 0.5)), 0.0, 1.0)
    cov_y = np.clip(np.minimum(ys + 0.5 - y0, y1 - (ys - 0.5)), 0.0, 1.0)
    cov = (cov_y[:, None] * cov_x[None, :])[..., None]
    old = img[ya:yb + 1, xa:xb + 1].astype(np.float32)
    img[ya:yb + 1, xa:xb + 1] = np.clip(block * cov + old * (1.0 - cov) + 0.5, 0, 255).astype(np.uint8)


def bench_texture(rects: list[ModuleRect], length_m: float, slope_m: float, texel_m: float,
                  module_type: str, gain: float, seed: int) -> np.ndarray:
    """Texture of one whole bench in its plane: modules, frames and dark inter-module gaps.

    Parameters
    ----------
    rects : module footprints in bench coordinates [m] (origin at the bench's TL corner)
    length_m, slope_m : bench extent along the row and down the slope [m]
    texel_m : texel size [m]
    module_type : key of MODULE_STYLES (unknown types use "default")
    gain : lighting gain baked in (ambient + diffuse sun term) [-]
    seed : colour-variation seed
    """
    w = int(round(length_m / texel_m)) + 1
    h = int(round(slope_m / texel_m)) + 1
    img = np.empty((h, w, 3), np.uint8)
    img[:] = GAP_BGR
    style = MODULE_STYLES.get(module_type, MODULE_STYLES["default"])
    rng = np.random.default_rng(seed)
    for r in rects:
        paint_module(img, r.s0_m / texel_m, r.t0_m / texel_m, r.s1_m / texel_m, r.t1_m / texel_m,
                     texel_m, style, r.portrait, rng)
    if gain != 1.0:
        img = np.clip(img.astype(np.float32) * gain, 0, 255).astype(np.uint8)
    return img


def back_texture(length_m: float, slope_m: float, texel_m: float, gain: float) -> np.ndarray:
    """Back side of a bench (seen from behind): grey backsheets crossed by dark purlins."""
    w = int(round(length_m / texel_m)) + 1
    h = int(round(slope_m / texel_m)) + 1
    img = np.full((h, w, 3), 150, np.float32)
    ys = np.arange(h)
    for frac in (0.2, 0.8):
        band = np.abs(ys - frac * (h - 1)) < max(0.04 / texel_m, 1.0)
        img[band] = 70
    return np.clip(img * gain, 0, 255).astype(np.uint8)


def _periodic_noise(size: int, rng: np.random.Generator, scale_px: float) -> np.ndarray:
    """Tileable smooth noise (FFT-filtered white noise), zero mean, unit std, (size, size)."""
    white = rng.normal(size=(size, size))
    f = np.fft.fftfreq(size)
    k2 = f[:, None] ** 2 + f[None, :] ** 2
    filt = np.exp(-k2 * (np.pi * scale_px) ** 2)
    out = np.real(np.fft.ifft2(np.fft.fft2(white) * filt))
    out -= out.mean()
    return out / max(out.std(), 1e-9)


def ground_tile(kind: str, seed: int, size_px: int = 1024, gain: float = 1.0) -> np.ndarray:
    """Tileable ground texture (BGR uint8, size_px square).

    Parameters
    ----------
    kind : "grass", "gravel" or "soil"
    seed : texture seed
    size_px : tile size [px] (the renderer chooses the texel size)
    gain : lighting gain baked in [-]
    """
    if kind not in GROUND_KINDS:
        raise ValueError(f"ground kind {kind!r} is not one of {GROUND_KINDS}")
    rng = np.random.default_rng(seed)
    macro = _periodic_noise(size_px, rng, size_px / 6.0)
    mid = _periodic_noise(size_px, rng, 12.0)
    fine = _periodic_noise(size_px, rng, 1.2)
    if kind == "grass":
        base = np.array([55, 120, 95], np.float32)  # BGR: green
        patches = np.array([40, 110, 140], np.float32)  # dry yellowish
        mix = np.clip(0.5 + 0.35 * macro + 0.2 * mid, 0, 1)[..., None]
        img = base * (1 - mix) + patches * mix
        img *= (1.0 + 0.18 * fine + 0.08 * mid)[..., None]
    elif kind == "gravel":
        base = np.array([128, 132, 138], np.float32)
        img = base * (1.0 + 0.1 * macro + 0.08 * mid)[..., None]
        stones = _periodic_noise(size_px, rng, 2.5)
        img *= (1.0 + 0.22 * np.sign(stones) * np.abs(stones) ** 0.7 + 0.1 * fine)[..., None]
    else:  # soil
        base = np.array([70, 100, 130], np.float32)
        wet = np.array([50, 70, 90], np.float32)
        mix = np.clip(0.5 + 0.3 * macro + 0.2 * mid, 0, 1)[..., None]
        img = base * (1 - mix) + wet * mix
        img *= (1.0 + 0.12 * fine)[..., None]
        tufts = _periodic_noise(size_px, rng, 3.0) > 1.6
        img[tufts] = (60, 115, 90)
    return np.clip(img * gain, 0, 255).astype(np.uint8)
