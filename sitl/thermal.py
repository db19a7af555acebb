"""Thermal world model: what a radiometric LWIR camera sees of a PV plant in the sun.

Every temperature here is in kelvin inside and degC at the edges (`ThermalConditions`).

Module temperature (Faiman model, IEC 61853-2): the cell temperature of a module in operation is

    T_mod = T_amb + G_poa / (U0 + U1 * v_wind),   U0 = 25 W/(m² K), U1 = 6.84 W s/(m³ K),

with the plane-of-array irradiance ``G_poa`` (beam + isotropic diffuse + ground reflected,
`inspector.mission.sun.plane_irradiance_w_m2`, clear sky). 800 W/m² at 2 m/s give +20.7 K.
Each module gets a small seeded random offset (mounting, wind exposure; 1 sigma 0.3 K) and each
cell a smaller one (0.2 K). Aluminium frames run cooler: their excess over ambient is a fraction
(0.5) of the module's. The back side (backsheet) is 1.5 K below the cells, purlins near ambient.

Ground: ``T_amb + k_ground * G_h / 1000`` in the sun (grass +6 K, soil +14 K, gravel +16 K per
1000 W/m² horizontal) and ``T_amb + 1 K`` in the benches' shadows, with a texture of +-1 K.

Sky: the effective band (8-14 um) sky emissivity grows with the air mass (the classical
``eps_sky(el) = 1 - (1 - eps_z) ** (1 / sin el)`` model) and the sky's apparent temperature is
``eps_sky ** 0.25 * T_amb``; ``eps_z = 0.56`` puts a clear zenith ~40 K below ambient and the
horizon at ambient.

Apparent temperature (what the camera reports with its emissivity set to 1). Broadband
(Stefan-Boltzmann) approximation of the band radiance:

    T_app^4 = eps(theta) * T_s^4 + (1 - eps(theta)) * T_refl^4

- glass emissivity 0.85 at normal incidence, constant to 60 deg view angle, then falling as
  ``eps_n * (1 - ((theta - 60) / 30)²)`` to 0 at grazing incidence (smooth at 60 deg): at grazing
  angles a module reflects its surroundings instead of showing its own temperature;
- ``T_refl`` for the glass is the sky temperature in the mirror direction (or the ground when the
  mirror ray points down); diffuse surfaces (frames 0.6 anodised, backsheet 0.9, ground 0.95)
  reflect the hemispherical sky (its value at 30 deg elevation);
- the Sun reflected in the glass adds a blob of ``sun_reflection_k`` (15 K) peak, scaled by the
  reflectance ``(1 - eps)/(1 - eps_n)``, Gaussian in the angle between the mirror ray and the
  Sun (1 sigma 1.2 deg).

Defects (IEC TS 62446-3 classes), seeded per module, listed in ``truth/defects.csv``:

- ``hot_cell``: one cell hotter by 10-30 K (cell crack / partial shading);
- ``hot_substring``: one substring (a third of the cells, one bypass diode active) hotter by the
  power it no longer delivers, ``eta * G_poa / (U0 + U1 v)`` (+3.7 K at 800 W/m²), plus 1 K;
- ``open_module``: the whole module (disconnected, open circuit) hotter by ``eta * G_poa /
  (U0 + U1 v)``, eta = 0.18;
- ``pid``: potential-induced degradation, the cells along the frame (strongest along the
  bottom edge) hotter by up to ``pid_k`` (4 K), inner cells occasionally by a third of that.

Cells: 60-cell modules, 6 x 10 (portrait) or 10 x 6 (landscape) like `sitl.textures`; a
substring is two cell columns along the module's long side.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from inspector.errors import SimulatorError
from inspector.mission.sun import plane_irradiance_w_m2
from inspector.plant import Plant

from sitl import textures as tx
from sitl.world import World

K0 = 273.15
SIGMA_SB = 5.670374419e-8
DEFECT_KINDS = ("hot_cell", "hot_substring", "open_module", "pid")
DEFECTS_CSV_COLUMNS = ("module_id", "kind", "delta_k", "cells")
GROUND_HEATING_K = {"grass": 6.0, "soil": 14.0, "gravel": 16.0}


@dataclass(frozen=True, slots=True)
class ThermalConditions:
    """Weather and material constants of a thermal scene.

    ambient_c : air temperature [degC]
    wind_m_s : wind speed at module height [m/s]
    dni_w_m2 : beam normal irradiance [W/m²]
    diffuse_factor : diffuse horizontal / beam normal (Masters' C) [-]
    u0_w_m2k, u1_w_s_m3k : Faiman heat-loss coefficients
    efficiency : module electrical efficiency (heat not produced while delivering power) [-]
    module_sigma_k, cell_sigma_k : random module / cell temperature offsets (1 sigma) [K]
    frame_fraction : frame excess temperature over ambient / module excess [-]
    glass_emissivity, frame_emissivity, back_emissivity, ground_emissivity : at normal view [-]
    falloff_start_deg : view angle where the glass emissivity starts to fall [deg]
    sky_emissivity_zenith : effective band emissivity of the clear zenith sky [-]
    sun_reflection_k : peak apparent excess of the Sun's reflection in the glass [K]
    sun_reflection_sigma_deg : its angular width (1 sigma) [deg]
    pid_k : peak cell excess of a PID-affected module [K]
    hot_cell_k : (min, max) range of hot-cell excess [K]
    """

    ambient_c: float = 25.0
    wind_m_s: float = 2.0
    dni_w_m2: float = 850.0
    diffuse_factor: float = 0.12
    u0_w_m2k: float = 25.0
    u1_w_s_m3k: float = 6.84
    efficiency: float = 0.18
    module_sigma_k: float = 0.3
    cell_sigma_k: float = 0.2
    frame_fraction: float = 0.5
    glass_emissivity: float = 0.85
    frame_emissivity: float = 0.6
    back_emissivity: float = 0.9
    ground_emissivity: float = 0.95
    falloff_start_deg: float = 60.0
    sky_emissivity_zenith: float = 0.56
    sun_reflection_k: float = 15.0
    sun_reflection_sigma_deg: float = 1.2
    pid_k: float = 4.0
    hot_cell_k: tuple[float, float] = (10.0, 30.0)

    def __post_init__(self) -> None:
        for name in ("glass_emissivity", "frame_emissivity", "back_emissivity", "ground_emissivity",
                     "sky_emissivity_zenith", "efficiency", "frame_fraction"):
            v = getattr(self, name)
            if not (0.0 < v <= 1.0):
                raise SimulatorError(f"thermal conditions: {name} = {v} must be in (0, 1]")
        for name in ("wind_m_s", "dni_w_m2", "diffuse_factor", "module_sigma_k", "cell_sigma_k",
                     "sun_reflection_k", "pid_k"):
            if not (getattr(self, name) >= 0):
                raise SimulatorError(f"thermal conditions: {name} = {getattr(self, name)} must be >= 0")
        if not (self.u0_w_m2k > 0 and self.u1_w_s_m3k >= 0 and self.sun_reflection_sigma_deg > 0):
            raise SimulatorError("thermal conditions: u0 > 0, u1 >= 0 and sun_reflection_sigma_deg > 0 required")
        if not (0.0 <= self.falloff_start_deg < 90.0):
            raise SimulatorError(f"thermal conditions: falloff_start_deg = {self.falloff_start_deg} must be in [0, 90)")
        if not (-60.0 <= self.ambient_c <= 60.0):
            raise SimulatorError(f"thermal conditions: ambient_c = {self.ambient_c} must be in [-60, 60] degC")

    @property
    def ambient_k(self) -> float:
        return self.ambient_c + K0

    @property
    def heat_loss_w_m2k(self) -> float:
        """Faiman U = U0 + U1 v [W/(m² K)]."""
        return self.u0_w_m2k + self.u1_w_s_m3k * self.wind_m_s


# --------------------------------------------------------------------------- physics helpers


def faiman_excess_k(poa_w_m2, cond: ThermalConditions) -> np.ndarray:
    """Module (cell) temperature above ambient in operation, Faiman model [K]."""
    return np.asarray(poa_w_m2, float) / cond.heat_loss_w_m2k


def open_circuit_excess_k(poa_w_m2, cond: ThermalConditions) -> np.ndarray:
    """Extra heating of cells that deliver no power (open module, bypassed substring) [K]."""
    return cond.efficiency * np.asarray(poa_w_m2, float) / cond.heat_loss_w_m2k


def glass_emissivity(view_angle_deg, eps_n: float, start_deg: float = 60.0) -> np.ndarray:
    """Directional emissivity: eps_n up to `start_deg`, then eps_n * (1 - x²), x = (theta - start) / (90 - start)."""
    th = np.clip(np.asarray(view_angle_deg, float), 0.0, 90.0)
    x = np.clip((th - start_deg) / (90.0 - start_deg), 0.0, 1.0)
    return eps_n * (1.0 - x * x)


def sky_temperature_k(elevation_rad, ambient_k: float, eps_zenith: float) -> np.ndarray:
    """Apparent band temperature of a clear sky at an elevation above the horizon [K]."""
    s = np.clip(np.sin(np.asarray(elevation_rad, float)), 1e-3, 1.0)
    eps = 1.0 - (1.0 - eps_zenith) ** (1.0 / s)
    return ambient_k * eps ** 0.25


def apparent_temperature_k(t_surface_k, emissivity, t_reflected_k) -> np.ndarray:
    """Camera temperature (emissivity setting 1): (eps T_s^4 + (1 - eps) T_refl^4) ** 0.25 [K]."""
    e = np.asarray(emissivity, float)
    return (e * np.asarray(t_surface_k, float) ** 4 + (1.0 - e) * np.asarray(t_reflected_k, float) ** 4) ** 0.25


# --------------------------------------------------------------------------- defects


@dataclass(frozen=True, slots=True)
class Defect:
    """A seeded thermal anomaly of one module.

    module_id : plant module id; kind : one of DEFECT_KINDS
    delta_k : peak surface excess over the healthy module [K]
    cells : ((ix, iy, delta_k), ...) affected cells (ix across the width from the left edge, iy
        down from the top edge) and each cell's excess; empty tuple = the whole module's cells
    """

    module_id: str
    kind: str
    delta_k: float
    cells: tuple[tuple[int, int, float], ...] = ()

    def __post_init__(self) -> None:
        if self.kind not in DEFECT_KINDS:
            raise SimulatorError(f"defect of {self.module_id}: kind = {self.kind!r} must be one of {DEFECT_KINDS}")
        if not (self.delta_k > 0):
            raise SimulatorError(f"defect of {self.module_id}: delta_k = {self.delta_k} must be > 0")

    def csv_row(self) -> str:
        cells = ";".join(f"{ix}:{iy}:{d:.2f}" for ix, iy, d in self.cells)
        return f"{self.module_id},{self.kind},{self.delta_k:.3f},{cells}"


def module_cells(width_m: float, height_m: float) -> tuple[int, int]:
    """(cells across the width, cells down the height) of a 60-cell module (as `sitl.textures`)."""
    return tx._module_cells(height_m >= width_m)


def cell_quad_fractions(ix: int, iy: int, width_m: float, height_m: float) -> np.ndarray:
    """(4, 2) corners TL, TR, BR, BL of one cell in module fractions (u along TL->TR, v along TL->BL)."""
    nx, ny = module_cells(width_m, height_m)
    fu, fv = tx.FRAME_WIDTH_M / width_m, tx.FRAME_WIDTH_M / height_m
    cw, ch = (1 - 2 * fu) / nx, (1 - 2 * fv) / ny
    u0, v0 = fu + ix * cw, fv + iy * ch
    return np.array([[u0, v0], [u0 + cw, v0], [u0 + cw, v0 + ch], [u0, v0 + ch]])


def make_defect(kind: str, module_id: str, width_m: float, height_m: float, poa_w_m2: float,
                cond: ThermalConditions, rng: np.random.Generator) -> Defect:
    """One defect of the given kind with the model's excess temperature (module docstring)."""
    nx, ny = module_cells(width_m, height_m)
    oc = float(open_circuit_excess_k(poa_w_m2, cond))
    if kind == "hot_cell":
        d = float(rng.uniform(*cond.hot_cell_k))
        return Defect(module_id, kind, d, ((int(rng.integers(0, nx)), int(rng.integers(0, ny)), d),))
    if kind == "hot_substring":
        d = oc + 1.0
        k = int(rng.integers(0, 3))
        if height_m >= width_m:  # portrait: substrings are pairs of cell columns
            cells = tuple((ix, iy, d) for ix in (2 * k, 2 * k + 1) for iy in range(ny))
        else:
            cells = tuple((ix, iy, d) for iy in (2 * k, 2 * k + 1) for ix in range(nx))
        return Defect(module_id, kind, d, cells)
    if kind == "open_module":
        return Defect(module_id, kind, oc, ())
    if kind == "pid":
        cells = []
        for iy in range(ny):
            for ix in range(nx):
                edge = ix in (0, nx - 1) or iy in (0, ny - 1)
                if iy == ny - 1:
                    f = rng.uniform(0.8, 1.0)
                elif edge:
                    f = rng.uniform(0.45, 0.8)
                elif rng.random() < 0.3:
                    f = rng.uniform(0.15, 0.35)
                else:
                    continue
                cells.append((ix, iy, round(float(cond.pid_k * f), 3)))
        return Defect(module_id, kind, max(c[2] for c in cells), tuple(cells))
    raise SimulatorError(f"unknown defect kind {kind!r}; valid: {DEFECT_KINDS}")


def seed_defects(plant: Plant, rng: np.random.Generator, cond: ThermalConditions, poa_w_m2: np.ndarray,
                 per_kind: int = 1, rows=None, exclude_ends: bool = True) -> tuple[Defect, ...]:
    """Seed `per_kind` defects of every kind on distinct random modules of the given rows.

    exclude_ends : keep defects off the bench-end columns (those are anchors, often cropped)
    """
    rows = plant.row_ids() if rows is None else list(rows)
    cand = []
    for r in rows:
        for b in plant.benches(r):
            cols = range(1, b.n_cols - 1) if exclude_ends and b.n_cols > 2 else range(b.n_cols)
            for c in cols:
                cand.extend(int(i) for i in b.grid[:, c] if i >= 0)
    n = per_kind * len(DEFECT_KINDS)
    if len(cand) < n:
        raise SimulatorError(f"seed_defects: {n} defects requested but only {len(cand)} candidate modules")
    pick = rng.choice(np.array(cand), size=n, replace=False)
    out = []
    for j, i in enumerate(pick):
        m = plant.modules[int(i)]
        out.append(make_defect(DEFECT_KINDS[j % len(DEFECT_KINDS)], m.id, m.width_m, m.height_m,
                               float(poa_w_m2[int(i)]), cond, rng))
    return tuple(out)


def defects_csv(defects) -> str:
    """truth/defects.csv text: module_id,kind,delta_k,cells (cells: 'ix:iy:delta_k;...', empty = whole module)."""
    return ",".join(DEFECTS_CSV_COLUMNS) + "\n" + "".join(d.csv_row() + "\n" for d in defects)


def read_defects_csv(text: str) -> tuple[Defect, ...]:
    """Inverse of `defects_csv`."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines or lines[0].split(",") != list(DEFECTS_CSV_COLUMNS):
        raise SimulatorError(f"defects.csv: header must be {','.join(DEFECTS_CSV_COLUMNS)}")
    out = []
    for k, ln in enumerate(lines[1:], start=2):
        parts = ln.split(",")
        if len(parts) != 4:
            raise SimulatorError(f"defects.csv line {k}: expected 4 fields, got {len(parts)}")
        cells = tuple((int(a), int(b), float(c)) for a, b, c in (x.split(":") for x in parts[3].split(";") if x))
        out.append(Defect(parts[0], parts[1], float(parts[2]), cells))
    return tuple(out)


# --------------------------------------------------------------------------- the thermal world


@dataclass(frozen=True, slots=True)
class ModuleThermal:
    """Per truth-module temperatures of a thermal world (index = truth plant module index)."""

    poa_w_m2: np.ndarray  # (N,) plane-of-array irradiance
    nominal_k: np.ndarray  # (N,) healthy cell temperature incl. the module's random offset
    offset_k: np.ndarray  # (N,) that random offset


@dataclass
class ThermalWorld:
    """A `World` with temperatures: conditions, per-module temperatures and seeded defects.

    Build it with `ThermalWorld.create`; the renderer (`sitl.render_thermal`) reads it.
    """

    world: World
    cond: ThermalConditions
    modules: ModuleThermal
    defects: tuple[Defect, ...] = ()
    seed: int = 0
    defect_by_index: dict = field(default_factory=dict)

    @staticmethod
    def create(world: World, cond: ThermalConditions | None = None, seed: int = 0, defects=None,
               defects_per_kind: int = 0, defect_rows=None) -> "ThermalWorld":
        """Temperatures for every truth module; `defects` given, or `defects_per_kind` seeded."""
        cond = cond or ThermalConditions()
        plant = world.truth
        s = world.lighting.sun
        c = plant.corners_m
        normals = np.cross(c[:, 3] - c[:, 0], c[:, 1] - c[:, 0])  # front normals (as the renderer)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        poa = plane_irradiance_w_m2(normals, s, cond.dni_w_m2, cond.diffuse_factor)
        rng = np.random.default_rng([seed, 0x7E4A])
        off = rng.normal(0.0, cond.module_sigma_k, len(plant))
        nominal = cond.ambient_k + faiman_excess_k(poa, cond) + off
        mt = ModuleThermal(poa, nominal, off)
        if defects is None:
            defects = (seed_defects(plant, np.random.default_rng([seed, 0xDEF]), cond, poa, defects_per_kind,
                                    defect_rows) if defects_per_kind > 0 else ())
        by_idx = {}
        for d in defects:
            i = plant.index(d.module_id)
            if i in by_idx:
                raise SimulatorError(f"module {d.module_id} has two defects")
            by_idx[i] = d
        return ThermalWorld(world, cond, mt, tuple(defects), seed, by_idx)

    @property
    def sun_elevation_rad(self) -> float:
        return math.asin(float(np.clip(self.world.lighting.sun[2], -1, 1)))

    def ground_sun_k(self) -> float:
        """Sunlit ground temperature [K]."""
        s = self.world.lighting.sun
        g_h = self.cond.dni_w_m2 * (max(float(s[2]), 0.0) + self.cond.diffuse_factor)
        kind = self.world.appearance.ground_kind
        return self.cond.ambient_k + GROUND_HEATING_K.get(kind, 10.0) * g_h / 1000.0

    def ground_shadow_k(self) -> float:
        return self.cond.ambient_k + 1.0

    def sky_k(self, elevation_rad) -> np.ndarray:
        return sky_temperature_k(elevation_rad, self.cond.ambient_k, self.cond.sky_emissivity_zenith)

    def hemispherical_sky_k(self) -> float:
        """Representative sky temperature a diffuse surface reflects (the sky at 30 deg) [K]."""
        return float(self.sky_k(math.radians(30.0)))

    def expected_apparent_k(self, t_surface_k, view_angle_deg, t_reflected_k) -> np.ndarray:
        """Apparent temperature of glass at a view angle reflecting `t_reflected_k` (no sun blob) [K]."""
        eps = glass_emissivity(view_angle_deg, self.cond.glass_emissivity, self.cond.falloff_start_deg)
        return apparent_temperature_k(t_surface_k, eps, t_reflected_k)


def thermal_bench_texture(rects, length_m: float, slope_m: float, texel_m: float, module_type: str,
                          cond: ThermalConditions, seed: int) -> np.ndarray:
    """4-channel float32 texture of a bench chunk in its plane (texel grid as `sitl.textures`).

    Channels: 0 = excess fraction (surface excess over ambient / the bench's nominal module excess),
    1 = additive offset [K], 2 = emissivity at normal view, 3 = specular weight (1 glass, 0 diffuse).
    Module edges are blended by texel coverage so outlines are sub-texel exact.
    """
    w = int(round(length_m / texel_m)) + 1
    h = int(round(slope_m / texel_m)) + 1
    img = np.empty((h, w, 4), np.float32)
    img[:] = (0.12, 0.0, cond.ground_emissivity, 0.0)  # inter-module slits: shadowed rails / ground
    rng = np.random.default_rng(seed)
    dark_gain = 1.03 if module_type == "dark" else 1.0
    for r in rects:
        x0, y0, x1, y1 = r.s0_m / texel_m, r.t0_m / texel_m, r.s1_m / texel_m, r.t1_m / texel_m
        xa, xb = max(int(np.floor(x0 + 0.5)), 0), min(int(np.ceil(x1 - 0.5)), w - 1)
        ya, yb = max(int(np.floor(y0 + 0.5)), 0), min(int(np.ceil(y1 - 0.5)), h - 1)
        if xb < xa or yb < ya:
            continue
        xs = np.arange(xa, xb + 1, dtype=np.float32)
        ys = np.arange(ya, yb + 1, dtype=np.float32)
        fw = tx.FRAME_WIDTH_M / texel_m
        nx, ny = tx._module_cells(r.portrait)
        ix0, ix1, iy0, iy1 = x0 + fw, x1 - fw, y0 + fw, y1 - fw
        cw, chh = (ix1 - ix0) / nx, (iy1 - iy0) / ny
        gap = max(0.003 / texel_m, 0.35)
        cx, cy = (xs - ix0) / cw, (ys - iy0) / chh
        in_x, in_y = (cx >= 0) & (cx < nx), (cy >= 0) & (cy < ny)
        fxx, fyy = (cx - np.floor(cx)) * cw, (cy - np.floor(cy)) * chh
        cell = ((in_y & (fyy > gap * 0.5) & (fyy < chh - gap * 0.5))[:, None]
                & (in_x & (fxx > gap * 0.5) & (fxx < cw - gap * 0.5))[None, :])
        block = np.empty((ys.size, xs.size, 4), np.float32)
        block[:] = (0.96 * dark_gain, 0.0, cond.glass_emissivity, 1.0)  # backsheet between cells, under glass
        tint = rng.normal(0.0, cond.cell_sigma_k, size=(ny, nx)).astype(np.float32)
        ixs = np.clip(np.floor(cx).astype(int), 0, nx - 1)
        iys = np.clip(np.floor(cy).astype(int), 0, ny - 1)
        cells = np.zeros((ys.size, xs.size, 4), np.float32)
        cells[..., 0] = dark_gain
        cells[..., 1] = tint[iys][:, ixs]
        cells[..., 2] = cond.glass_emissivity
        cells[..., 3] = 1.0
        block[cell] = cells[cell]
        frame = ((ys < iy0) | (ys > iy1))[:, None] | ((xs < ix0) | (xs > ix1))[None, :]
        block[frame] = (cond.frame_fraction, 0.0, cond.frame_emissivity, 0.0)
        cov_x = np.clip(np.minimum(xs + 0.5 - x0, x1 - (xs - 0.5)), 0.0, 1.0)
        cov_y = np.clip(np.minimum(ys + 0.5 - y0, y1 - (ys - 0.5)), 0.0, 1.0)
        cov = (cov_y[:, None] * cov_x[None, :])[..., None]
        old = img[ya:yb + 1, xa:xb + 1]
        img[ya:yb + 1, xa:xb + 1] = block * cov + old * (1.0 - cov)
    return img


def thermal_back_texture(length_m: float, slope_m: float, texel_m: float, cond: ThermalConditions) -> np.ndarray:
    """Back side of a bench: backsheets 1.5 K below the cells, purlins near ambient (4 channels)."""
    w = int(round(length_m / texel_m)) + 1
    h = int(round(slope_m / texel_m)) + 1
    img = np.empty((h, w, 4), np.float32)
    img[:] = (1.0, -1.5, cond.back_emissivity, 0.0)
    ys = np.arange(h)
    for frac in (0.2, 0.8):
        band = np.abs(ys - frac * (h - 1)) < max(0.04 / texel_m, 1.0)
        img[band] = (0.2, 0.0, cond.frame_emissivity, 0.0)
    return img
