"""Radiometric thermal renderer of the TRUE plant (640x512 uint16 centi-kelvin + 8-bit view + truth).

It is the RGB renderer (`sitl.render.Renderer`) with other "paint": the same pinhole canvas,
bench chunks, painter's order, bench mask, distortion maps and truth (`render_truth`,
`render_with_truth` give the same `RenderTruth`), so the geometry is exact in the same way.
What differs (physics in `sitl.thermal`):

1. Bench chunk textures are 4-channel float32 (excess fraction, additive K, emissivity,
   specular weight; `thermal_bench_texture`), warped by the parent's `_draw_benches`.
2. Per frame an instance mask (painter's order) carries each module's random offset and its
   defect polygons (cells in module coordinates, projected and filled), so textures stay shared
   between chunks like the RGB ones.
3. The ground is the RGB ground texture's luminance turned into +-1 K around the sunlit ground
   temperature, cooler in the benches' shadows; the sky pixels get the sky temperature of their
   elevation.
4. Per canvas pixel: view angle to the bench normal -> directional emissivity; mirror ray ->
   reflected sky/ground temperature and the Sun's reflection; apparent temperature
   ``(eps T_s^4 + (1 - eps) T_refl^4) ** 0.25``.
5. Lens distortion (the parent's remap), optics blur (Gaussian, 0.6 px), noise: NETD 50 mK white,
   a fixed-pattern tile (30 mK) and a slow offset drift between flat-field corrections (0.15 K).

Output of `render_c`: (H, W) float32 apparent temperature [degC]; `render_radiometric` quantizes it
to uint16 centi-kelvin (`inspector.thermal.dn_from_celsius`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np

from inspector.camera import CameraModel
from inspector.thermal import dn_from_celsius
from inspector.types import Pose

from sitl.render import _BASE_TEXEL_M, _NEAR_M, RenderTruth, Renderer, _clip_halfplane
from sitl.thermal import (K0, ThermalWorld, cell_quad_fractions, defects_csv, glass_emissivity,
                          thermal_back_texture, thermal_bench_texture)

_THERMAL_TEXTURE_TAG = 0x7E57  # mixed into the texture seeds: thermal textures differ from the RGB ones


class ThermalRenderer(Renderer):
    """Renders apparent temperatures of the TRUE plant of a `ThermalWorld`.

    Parameters
    ----------
    tworld : thermal world (wraps the `World`: truth plant, appearance, lighting)
    cam : thermal camera model (e.g. `inspector.thermal.h20t_thermal_640()`)
    seed : noise seed
    netd_k : temporal noise (1 sigma) [K]
    fpn_k : fixed-pattern noise (1 sigma) [K]
    drift_k : amplitude of the slow offset drift [K]
    blur_sigma_px : optics blur [px]
    """

    def __init__(self, tworld: ThermalWorld, cam: CameraModel, seed: int = 0, netd_k: float = 0.05,
                 fpn_k: float = 0.03, drift_k: float = 0.15, blur_sigma_px: float = 0.6) -> None:
        if min(netd_k, fpn_k, drift_k, blur_sigma_px) < 0:
            raise ValueError("netd_k, fpn_k, drift_k and blur_sigma_px must be >= 0")
        self.tworld = tworld
        super().__init__(tworld.world, cam, seed=seed, noise_sigma=0.0, vignetting=0.0)
        self.netd_k, self.fpn_k, self.drift_k, self.blur_sigma_px = netd_k, fpn_k, drift_k, blur_sigma_px
        plant = self.world.truth
        # per-bench nominal temperature (mean of its healthy modules) and per-module offsets relative to it
        self._bench_nominal_k = np.zeros(len(plant.benches()) + 1, np.float32)
        nominal = tworld.modules.nominal_k - tworld.modules.offset_k
        for serial, b in enumerate(plant.benches(), start=1):
            self._bench_nominal_k[serial] = float(np.mean(nominal[b.module_indices]))
        self._module_offset_k = np.concatenate([[0.0], tworld.modules.nominal_k
                                                - self._bench_nominal_k[self._serial_of_module()]]).astype(np.float32)
        self._bench_normals = np.zeros((len(self._bench_nominal_k), 3), np.float32)  # by bench serial
        self._bench_normals[0] = (0.0, 0.0, 1.0)
        for ch in self._chunks:
            self._bench_normals[ch.serial] = ch.normal
        # ground: luminance of the RGB ground mip levels -> zero-mean unit texture
        self._ground_k_levels = []
        for lev in self._ground_levels:
            g = cv2.cvtColor(lev, cv2.COLOR_BGR2GRAY).astype(np.float32)
            self._ground_k_levels.append((g - g.mean()) / max(float(g.std()), 1e-6))
        # unit camera-frame rays of every canvas pixel
        yy, xx = np.mgrid[0:self._ch, 0:self._cw].astype(np.float32)
        rx = (xx - np.float32(self._kc[0, 2])) / np.float32(self._kc[0, 0])
        ry = (yy - np.float32(self._kc[1, 2])) / np.float32(self._kc[1, 1])
        nrm = np.sqrt(rx * rx + ry * ry + 1.0)
        self._rays_c = (rx / nrm, ry / nrm, 1.0 / nrm)  # three float32 planes
        rng = np.random.default_rng([self.seed, 0x7F11])
        h, w = cam.height, cam.width
        self._fpn = (rng.normal(0.0, 1.0, (h, w)) * fpn_k).astype(np.float32)
        self._drift_f = rng.uniform(0.005, 0.03, 2)
        self._drift_ph = rng.uniform(0, 2 * np.pi, 2)
        s = self.world.lighting.sun
        self._sun = s / np.linalg.norm(s)
        cond = tworld.cond
        self._cos_grid = np.linspace(0.0, 1.0, 2049)
        self._eps_lut = glass_emissivity(np.degrees(np.arccos(self._cos_grid)), 1.0, cond.falloff_start_deg)
        self._sin_grid = np.linspace(0.0, 1.0, 2049)
        self._sky_vals = tworld.sky_k(np.arcsin(np.maximum(self._sin_grid, 1e-3)))

    def _sky_lut(self, sin_el: np.ndarray) -> np.ndarray:
        """Sky temperature [K] for rays with the given sin(elevation) (table lookup)."""
        return np.interp(sin_el, self._sin_grid, self._sky_vals).astype(np.float32)

    def _serial_of_module(self) -> np.ndarray:
        out = np.zeros(len(self.world.truth), int)
        for ch in self._chunks:
            out[ch.modules] = ch.serial
        return out

    # ------------------------------------------------------------------ textures (parent's rip-map logic)
    def _base_texture(self, chunk, front: bool) -> np.ndarray:
        cond = self.tworld.cond
        if front:
            # integers only: a str in the tuple hashes differently in every process (PYTHONHASHSEED), which
            # made the thermal frames of one seed differ between runs; 0x7E57 tags the thermal textures
            seed = hash((self.world.appearance.texture_seed, _THERMAL_TEXTURE_TAG, chunk.tex_key[4])) & 0x7FFFFFFF
            return thermal_bench_texture(list(chunk.rects), chunk.length_m, chunk.slope_m, _BASE_TEXEL_M,
                                         chunk.module_type, cond, seed)
        return thermal_back_texture(chunk.length_m, chunk.slope_m, _BASE_TEXEL_M, cond)

    # ------------------------------------------------------------------ drawing
    def _ground_k(self, pose: Pose) -> np.ndarray:
        """(canvas H, W) float32 ground surface temperature [K] (sun / shadow, textured)."""
        app, light = self.world.appearance, self.world.lighting
        r_cw = pose.r_cam_from_world
        c = pose.position_m
        g = self.world.ground_z_m
        height = max(c[2] - g, 0.5)
        fwd = pose.r_world_from_cam[:, 2]
        footprint_m = 2.0 * height / max(-fwd[2], 0.05) / self.cam.fx
        level = 0
        while level + 1 < len(self._ground_k_levels) and app.ground_texel_m * 2 ** (level + 1) <= footprint_m:
            level += 1
        tg = app.ground_texel_m * 2 ** level
        cols = np.stack([r_cw @ np.array([tg, 0.0, 0.0]), r_cw @ np.array([0.0, -tg, 0.0]),
                         r_cw @ (np.array([0.0, 0.0, g]) - c)], axis=1)
        tex = cv2.warpPerspective(self._ground_k_levels[level], self._kg @ cols, (self._gw, self._gh),
                                  flags=cv2.INTER_LINEAR | cv2.WARP_FILL_OUTLIERS, borderMode=cv2.BORDER_WRAP)
        t_sun, t_shadow = self.tworld.ground_sun_k(), self.tworld.ground_shadow_k()
        sun_frac = np.ones((self._gh, self._gw), np.float32)
        s = light.sun
        if s[2] > 0.02:
            z, u, v = self._shadow_quads_px(pose, s)
            drew = False
            for i in np.flatnonzero((z > _NEAR_M).all(axis=1)):
                q = np.stack([u[i], v[i]], axis=1)
                if q[:, 0].max() < 0 or q[:, 0].min() > self._gw or q[:, 1].max() < 0 or q[:, 1].min() > self._gh:
                    continue
                cv2.fillConvexPoly(sun_frac, np.round(q * 16).astype(np.int32), 0.0, cv2.LINE_8, shift=4)
                drew = True
            if drew:
                sun_frac = cv2.GaussianBlur(sun_frac, (0, 0), 2.0)  # soft penumbra + heat spreading
        half = t_shadow + (t_sun - t_shadow) * sun_frac + 1.0 * tex
        return cv2.resize(half, (self._cw, self._ch), interpolation=cv2.INTER_LINEAR)

    def _module_layers(self, pose: Pose, order: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """Instance mask (module index + 1, painter's order) and defect excess [K] on the canvas."""
        plant = self.world.truth
        inst = np.zeros((self._ch, self._cw), np.uint16)
        defect = np.zeros((self._ch, self._cw), np.float32)
        if not order:
            return inst, defect
        idx = np.concatenate([self._chunks[ci].modules for ci in order])
        px, _ = self._canvas_project(pose, plant.corners_m[idx].reshape(-1, 3))
        px = px.reshape(-1, 4, 2)
        for k, i in enumerate(idx):
            cv2.fillConvexPoly(inst, np.round(px[k] * 16).astype(np.int32), int(i) + 1, cv2.LINE_8, shift=4)
            d = self.tworld.defect_by_index.get(int(i))
            if d is not None:
                self._draw_defect(pose, int(i), d, defect)
        return inst, defect

    def _draw_defect(self, pose: Pose, i: int, d, canvas: np.ndarray) -> None:
        m = self.world.truth.modules[i]
        c = self.world.truth.corners_m[i]
        if d.cells:
            quads = [(cell_quad_fractions(ix, iy, m.width_m, m.height_m), dk) for ix, iy, dk in d.cells]
        else:
            fu, fv = 0.035 / m.width_m, 0.035 / m.height_m
            quads = [(np.array([[fu, fv], [1 - fu, fv], [1 - fu, 1 - fv], [fu, 1 - fv]]), d.delta_k)]
        for q, dk in quads:
            u, v = q[:, 0:1], q[:, 1:2]
            pts = c[0] + u * (c[1] - c[0]) + v * (c[3] - c[0])
            p, z = self._canvas_project(pose, pts)
            if (z <= _NEAR_M).any():
                continue
            cv2.fillConvexPoly(canvas, np.round(p * 16).astype(np.int32), float(dk), cv2.LINE_8, shift=4)

    def _apparent_canvas_k(self, pose: Pose, sun_reflection: bool = True):
        """Apparent temperature on the undistorted canvas [K], plus the geometry for the truth."""
        tw, cond = self.tworld, self.tworld.cond
        t_amb = cond.ambient_k
        order, quads = self._visible_chunks(pose)
        mat = np.zeros((self._ch, self._cw, 4), np.float32)
        self._draw_benches(pose, mat, order, quads)
        serial = self._bench_mask(pose, order, quads)
        inst, defect = self._module_layers(pose, order)
        t_ground = self._ground_k(pose)
        on_bench = serial > 0
        # ground (diffuse, emissivity 0.95, reflecting the hemispherical sky) everywhere first
        t_hemi4 = np.float32(tw.hemispherical_sky_k() ** 4)
        e_g = np.float32(cond.ground_emissivity)
        tg2 = t_ground * t_ground
        t_app = np.sqrt(np.sqrt(e_g * tg2 * tg2 + (1 - e_g) * t_hemi4))
        r_wc = pose.r_world_from_cam.astype(np.float32)
        cx, cy, cz = self._rays_c
        # sky: pixels whose ray does not hit the ground (or hits it beyond ~1500 x the height)
        rz_all = r_wc[2, 0] * cx + r_wc[2, 1] * cy + r_wc[2, 2] * cz
        height = max(pose.position_m[2] - self.world.ground_z_m, 0.5)
        sky = (~on_bench) & (rz_all > -height / 1500.0)
        if sky.any():
            t_app[sky] = self._sky_lut(rz_all[sky])
        sel = np.flatnonzero(on_bench.ravel())
        if sel.size:
            m = mat.reshape(-1, 4)[sel]
            ser = serial.ravel()[sel]
            ins = inst.ravel()[sel]
            nominal = self._bench_nominal_k[ser]
            t_s = t_amb + m[:, 0] * (nominal - t_amb + self._module_offset_k[ins]) + m[:, 1]
            t_s += np.where(ins > 0, defect.ravel()[sel], 0.0).astype(np.float32)
            spec = m[:, 3]
            c3 = [c.ravel()[sel] for c in (cx, cy, cz)]
            r = [r_wc[k, 0] * c3[0] + r_wc[k, 1] * c3[1] + r_wc[k, 2] * c3[2] for k in range(3)]
            n = [self._bench_normals[:, k][ser] for k in range(3)]
            dn = r[0] * n[0] + r[1] * n[1] + r[2] * n[2]
            eps_dir = np.interp(np.abs(dn), self._cos_grid, self._eps_lut).astype(np.float32)
            eps = m[:, 2] * (1.0 - spec + spec * eps_dir)
            refl = [r[k] - 2.0 * dn * n[k] for k in range(3)]
            rz = refl[2]
            t_mirror = np.where(rz > 0, self._sky_lut(rz), np.float32(tw.ground_sun_k()))
            t_refl = np.where(spec > 0.5, t_mirror, np.float32(tw.hemispherical_sky_k()))
            ts2, tr2 = t_s * t_s, t_refl * t_refl
            t_b = np.sqrt(np.sqrt(eps * ts2 * ts2 + (1.0 - eps) * tr2 * tr2))
            if sun_reflection and cond.sun_reflection_k > 0 and self._sun[2] > 0:
                sx, sy, sz = (float(v) for v in self._sun)
                ang2 = 2.0 * (1.0 - np.clip(refl[0] * sx + refl[1] * sy + refl[2] * sz, -1.0, 1.0))
                sig2 = 2.0 * math.radians(cond.sun_reflection_sigma_deg) ** 2
                near = ang2 < 9.0 * sig2
                if near.any():
                    refl_w = (1.0 - eps[near]) / max(1.0 - cond.glass_emissivity, 1e-6)
                    t_b[near] += spec[near] * refl_w * cond.sun_reflection_k * np.exp(-ang2[near] / sig2)
            t_app.reshape(-1)[sel] = t_b
        return t_app.astype(np.float32), order, quads, serial

    # ------------------------------------------------------------------ public API
    def render_c(self, pose: Pose, *, t_s: float = 0.0, noise: bool = True, sun_reflection: bool = True
                 ) -> np.ndarray:
        """Apparent temperature image [degC], (H, W) float32, distorted like the real camera."""
        img, _ = self._render_thermal(pose, t_s, noise, sun_reflection, truth=False, masks=False)
        return img

    def render_radiometric(self, pose: Pose, *, t_s: float = 0.0, noise: bool = True,
                           sun_reflection: bool = True) -> np.ndarray:
        """Radiometric frame: uint16 centi-kelvin (T_C = DN * 0.01 - 273.15)."""
        return dn_from_celsius(self.render_c(pose, t_s=t_s, noise=noise, sun_reflection=sun_reflection))

    def render_c_with_truth(self, pose: Pose, *, t_s: float = 0.0, noise: bool = True, sun_reflection: bool = True,
                            masks: bool = False) -> tuple[np.ndarray, RenderTruth]:
        """`render_c` and the parent's `RenderTruth` (visible modules, gaps, masks) in one pass."""
        return self._render_thermal(pose, t_s, noise, sun_reflection, truth=True, masks=masks)

    def render(self, pose: Pose, **kw) -> np.ndarray:  # the RGB API would silently mean something else
        raise TypeError("ThermalRenderer renders temperatures: use render_c / render_radiometric")

    def _render_thermal(self, pose, t_s, noise, sun_reflection, truth, masks):
        t_app, order, quads, serial = self._apparent_canvas_k(pose, sun_reflection)
        img = cv2.remap(t_app, self._map1, self._map2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        if self.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_sigma_px)
        img -= np.float32(K0)
        if noise:
            rng = np.random.default_rng([self.seed, int(round(float(t_s) * 1e6)) & 0xFFFFFFFFFFFF, 0x7E])
            drift = self.drift_k * sum(math.sin(2 * math.pi * f * t_s + p) for f, p in
                                       zip(self._drift_f, self._drift_ph)) / 2.0
            img += self._fpn + np.float32(drift)
            if self.netd_k > 0:
                img += rng.normal(0.0, self.netd_k, img.shape).astype(np.float32)
        rt = self._truth(pose, order, quads, serial, masks) if truth else None
        return img, rt


def write_thermal_truth(tworld: ThermalWorld, folder: Path, rig=None) -> None:
    """The thermal truth of a simulated run (the thermal datasets' format, docs/thermal.md).

    - ``defects.csv``: ``module_id,kind,delta_k,cells`` (`sitl.thermal.defects_csv`);
    - ``thermal_conditions.json``: ``conditions`` (weather, emissivities), ``sun_dir_enu``,
      ``module_poa_w_m2`` and ``module_nominal_c`` (healthy surface temperature incl. the module's
      random offset [degC]) per truth module id, ``sky_zenith_c``, ``sky_hemispherical_c``,
      ``ground_sun_c`` and the ``rig`` (`ThermalRig.to_json_dict`) when given.
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    plant = tworld.world.truth
    cond = tworld.cond
    (folder / "defects.csv").write_text(defects_csv(tworld.defects))
    doc = {"conditions": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cond).items()},
           "sun_dir_enu": [float(v) for v in tworld.world.lighting.sun],
           "sky_zenith_c": round(float(tworld.sky_k(math.pi / 2)) - K0, 3),
           "sky_hemispherical_c": round(tworld.hemispherical_sky_k() - K0, 3),
           "ground_sun_c": round(tworld.ground_sun_k() - K0, 3),
           "module_poa_w_m2": {plant.ids[i]: round(float(v), 1) for i, v in enumerate(tworld.modules.poa_w_m2)},
           "module_nominal_c": {plant.ids[i]: round(float(v) - K0, 3) for i, v in enumerate(tworld.modules.nominal_k)}}
    if rig is not None:
        doc["rig"] = rig.to_json_dict()
    (folder / "thermal_conditions.json").write_text(json.dumps(doc, indent=1))
