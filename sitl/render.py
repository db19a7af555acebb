"""A fast, geometrically exact renderer of the TRUE plant (BGR uint8 frames + truth).

How it works (per frame):

1. Everything is drawn into an ideal pinhole *canvas* (same focal length as the camera, large
   enough to hold the undistorted footprint of every image pixel).
2. Ground: a tileable texture on the plane ``z = ground_z_m`` warped by one homography at half
   resolution (wrap-around tiling), darkened inside the shadows the benches cast along the sun
   direction, then upscaled; sky above the horizon. Only the parts some canvas pixel outside
   every bench quad needs are looked up and upscaled (`_ground_blocks`; pixel-identical). The
   ground tiles and the half-resolution buffer are BGRA (OpenCV's 4-channel remap and resize are
   faster than the 3-channel ones; the same values per channel), the canvas is BGR.
3. Benches, far to near (painter's order handles occlusion): each bench is its own tilted plane.
   It is split into chunks of a few module columns; each chunk's pre-rendered texture (cells,
   busbars, bright aluminium frames, dark inter-module gaps; a mip level chosen from the chunk's
   depth) is warped by the exact plane-to-canvas homography (in bands clipped to the chunk's
   quad, replicated border) and copied in under the quad's rasterised outline, the same outline
   the bench mask of the truth uses. Textures are kept as BGRA for the faster 4-channel warp.
4. Sun glare: a blob around the direction of the specular reflection -r, r = 2(n.s)n - s, added
   on module pixels only.
5. Lens distortion: ``cv2.remap`` with maps precomputed once (distorted pixel -> canvas pixel by
   iterative undistortion), so projected corners (``inspector.camera.project_points``) coincide
   with the rendered edges; done in bands of 8 rows (`remap_banded`: same pixels, the source
   rows stay in the cache).
6. Optional motion blur, then exposure and vignetting in one multiply, then sensor noise from a
   precomputed tile at a per-frame offset (seeded by the renderer seed and ``t_s``).

Truth (``render_truth``): modules fully inside the image (all 4 distorted corners inside, in
front of the camera) and not occluded (a 5x5 grid of points inset 3 % inside the module all see
the module's own bench in the painter-ordered bench mask); visible bench gaps (centre inside the
image and every module of both facing end columns visible); optional instance-id and row-area
masks (distorted like the image).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from inspector.camera import CameraModel, distort_normalized, inside_image, project_points
from inspector.types import Pose

from sitl import textures as tx
from sitl.world import World

_NEAR_M = 0.3
_CHUNK_COLS = 6
_BASE_TEXEL_M = 0.004
_N_LEVELS = 6
_NOISE_PAD = 64
_REMAP_BAND_ROWS = 16  # cv2.remap in bands of rows: the source rows stream through the cache (~2x faster, same pixels)
_DISTORT_BAND_ROWS = 8  # the final distortion remap: 8-row bands measured ~0.6 ms (7 %) faster than 16
_BENCH_BAND_PX = 48  # bench warps in bands this thick, each clipped to the quad


@dataclass(frozen=True, slots=True)
class GapTruth:
    """One visible bench gap: its centre in distorted image pixels (DESIGN.md gaps.csv)."""

    row: int
    bench_a: int
    bench_b: int
    u_px: float
    v_px: float


@dataclass(frozen=True, slots=True)
class RenderTruth:
    """What a frame shows, for evaluation and training.

    visible_idx : (K,) truth-plant module indices fully inside and not occluded
    visible_ids : (K,) their ids
    visible_corners_px : (K, 4, 2) distorted pixel corners TL, TR, BR, BL
    gaps : visible bench gaps
    instance_mask : (H, W) uint16, plant module index + 1 (0 = background) or None
    row_mask : (H, W) uint8, 255 inside any bench outline (union of module quads and the
        slits between them; bench gaps excluded) or None
    """

    visible_idx: np.ndarray
    visible_ids: tuple[str, ...]
    visible_corners_px: np.ndarray
    gaps: tuple[GapTruth, ...]
    instance_mask: np.ndarray | None = None
    row_mask: np.ndarray | None = None


@dataclass(frozen=True, slots=True)
class _Chunk:
    """A few module columns of one bench: a planar textured quad."""

    serial: int  # bench serial (1-based) used in the bench mask
    origin_m: np.ndarray  # world position of the chunk's texture origin (s=0, t=0)
    e_s: np.ndarray  # unit vector along the bench
    e_t: np.ndarray  # unit vector down the slope
    length_m: float
    slope_m: float
    normal: np.ndarray
    corners_m: np.ndarray  # (4, 3) TL, TR, BR, BL
    modules: np.ndarray  # plant module indices
    tex_key: tuple
    rects: tuple  # ModuleRect in chunk coordinates
    module_type: str
    gain_front: float
    gain_back: float


class Renderer:
    """Renders the TRUE plant of a world through a camera model.

    Parameters
    ----------
    world : the synthetic world (truth plant, appearance, lighting)
    cam : camera model (intrinsics + OpenCV distortion)
    seed : noise seed (frames are a deterministic function of seed, pose and t_s)
    noise_sigma : sensor noise standard deviation [DN]
    vignetting : relative brightness loss at the image corners [-]

    Not safe for concurrent calls from several threads (per-frame buffers are reused).
    """

    def __init__(self, world: World, cam: CameraModel, seed: int = 0, noise_sigma: float = 3.0,
                 vignetting: float = 0.25) -> None:
        if noise_sigma < 0 or not (0 <= vignetting < 1):
            raise ValueError(f"noise_sigma = {noise_sigma} must be >= 0 and vignetting = {vignetting} in [0, 1)")
        self.world = world
        self.cam = cam
        self.seed = int(seed)
        self._setup_canvas()
        self._setup_chunks()
        self._tex_cache: dict[tuple, list] = {}
        self._chunk_tex: dict[tuple[int, bool], list] = {}  # (chunk, front) -> its list in _tex_cache
        gz = world.lighting.gain(np.array([0.0, 0.0, 1.0]))
        tile = tx.ground_tile(world.appearance.ground_kind, world.appearance.ground_seed, 1024, gz)
        self._ground_levels = [tile]
        for _ in range(4):
            self._ground_levels.append(cv2.pyrDown(self._ground_levels[-1], borderType=cv2.BORDER_WRAP))
        # the levels grown by one wrapped row and column: a bilinear lookup at wrapped coordinates
        # in [0, size) then never leaves the image (OpenCV's fast in-image path, same values as
        # BORDER_WRAP), kept as BGRA: OpenCV's 4-channel remap is ~30 % faster than the 3-channel one
        self._ground_padded = [cv2.cvtColor(cv2.copyMakeBorder(t, 0, 1, 0, 1, cv2.BORDER_WRAP), cv2.COLOR_BGR2BGRA)
                               for t in self._ground_levels]
        s = world.lighting.sun
        self._shadow_factor = world.lighting.ambient / max(gz, 1e-6) if s[2] > 0.02 else 1.0
        # the mean front normal (for the specular direction)
        n = world.truth.corners_m
        normals = np.cross(n[:, 3] - n[:, 0], n[:, 1] - n[:, 0])
        n_mean = normals.sum(axis=0)
        self._normal_mean = n_mean / np.linalg.norm(n_mean)
        r = 2 * float(self._normal_mean @ s) * self._normal_mean - s
        self._glare_dir = -r / np.linalg.norm(r)  # camera ray direction that sees the sun reflected
        rng = np.random.default_rng([self.seed, 0x401E])
        h, w = cam.height, cam.width
        noise = rng.normal(128.0, noise_sigma, (h + _NOISE_PAD, w + _NOISE_PAD, 3))
        noise = np.clip(np.round(noise), 0, 255).astype(np.int16) - 128
        # saturate(img + n - 128) == saturate(saturate(img + max(n - 128, 0)) - max(128 - n, 0)):
        # two cheap saturating uint8 ops instead of one addWeighted, bit-identical
        self._noise_pos = np.clip(noise, 0, 255).astype(np.uint8)
        self._noise_neg = np.clip(-noise, 0, 255).astype(np.uint8)
        self._noise_sigma = noise_sigma
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - cam.cx) / (0.5 * w)) ** 2 + ((yy - cam.cy) / (0.5 * w)) ** 2
        r2 /= r2.max()
        vig = (1.0 - vignetting * r2) * 255.0
        self._vignette = cv2.merge([np.clip(vig, 0, 255).astype(np.uint8)] * 3)

    # ------------------------------------------------------------------ setup
    def _setup_canvas(self) -> None:
        cam = self.cam
        h, w = cam.height, cam.width
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1).reshape(-1, 1, 2)
        if any(cam.dist):
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
            und = cv2.undistortPoints(pts, cam.k, cam.dist_array, None, None, None, crit).reshape(-1, 2)
            # one Newton-free polish: fixed-point step on the residual of the re-distortion
            for _ in range(2):
                res = distort_normalized(cam, und) - np.stack([(pts[:, 0, 0] - cam.cx) / cam.fx,
                                                              (pts[:, 0, 1] - cam.cy) / cam.fy], axis=1)
                und = und - res
        else:
            und = np.stack([(pts[:, 0, 0] - cam.cx) / cam.fx, (pts[:, 0, 1] - cam.cy) / cam.fy], axis=1)
        ux = und[:, 0] * cam.fx
        uy = und[:, 1] * cam.fy
        margin = 3
        self._ccx = -ux.min() + margin
        self._ccy = -uy.min() + margin
        # even sizes: the half-resolution ground then upscales by exactly 2 (pixel-aligned blocks)
        self._cw = (int(np.ceil(ux.max() + self._ccx + margin)) + 2) // 2 * 2
        self._ch = (int(np.ceil(uy.max() + self._ccy + margin)) + 2) // 2 * 2
        self._kc = np.array([[cam.fx, 0.0, self._ccx], [0.0, cam.fy, self._ccy], [0.0, 0.0, 1.0]])
        mx = (ux + self._ccx).reshape(h, w).astype(np.float32)
        my = (uy + self._ccy).reshape(h, w).astype(np.float32)
        self._map_f = (mx, my)
        self._map1, self._map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        # half-resolution ground canvas intrinsics (pixel centres: x_half = (x + 0.5) / 2 - 0.5)
        self._gw, self._gh = (self._cw + 1) // 2, (self._ch + 1) // 2
        self._kg = np.array([[cam.fx / 2, 0.0, (self._ccx + 0.5) / 2 - 0.5],
                             [0.0, cam.fy / 2, (self._ccy + 0.5) / 2 - 0.5], [0.0, 0.0, 1.0]])
        # per-frame work buffers (kept: no page faults, warm in the cache)
        self._canvas = np.empty((self._ch, self._cw, 3), np.uint8)
        self._half = np.empty((self._gh, self._gw, 4), np.uint8)  # BGRA, like the ground tiles
        self._cover = np.empty((self._ch, self._cw), np.uint8)
        self._shade = np.empty((self._gh, self._gw), np.uint8)  # one channel: the same factor for B, G, R
        self._shade4 = np.empty((self._gh, self._gw, 4), np.uint8)
        # flat scratch buffers for the bench warps (per texture dtype and channel count: BGRA
        # uint8 here, float32 for the thermal subclass), their BGR copy and the copy-in mask; each
        # chunk uses a contiguous (h, w, c) view of the first h * w * c elements (a strided view
        # of a canvas-sized image measured ~2 ms per frame slower: rows a canvas apart in memory)
        self._scratch: dict[tuple[str, int], np.ndarray] = {}
        self._tile_mask = np.empty(self._ch * self._cw, np.uint8)
        # coarse grid whose resize (INTER_LINEAR, pixel-centre aligned) lands on half-canvas pixels
        nu, nv = (self._gw + 3) // 4, (self._gh + 3) // 4
        self._gu = ((np.arange(nu, dtype=np.float32) + 0.5) * (self._gw / nu) - 0.5)[None, :]
        self._gv = ((np.arange(nv, dtype=np.float32) + 0.5) * (self._gh / nv) - 0.5)[:, None]

    @property
    def canvas_size(self) -> tuple[int, int]:
        """(width, height) of the internal pinhole canvas [px]."""
        return self._cw, self._ch

    def _setup_chunks(self) -> None:
        plant = self.world.truth
        light = self.world.lighting
        chunks: list[_Chunk] = []
        for serial, b in enumerate(plant.benches(), start=1):
            o = b.corners_m[0]
            e_s = b.corners_m[1] - o
            e_s /= np.linalg.norm(e_s)
            e_t = b.corners_m[3] - o
            e_t -= e_s * (e_t @ e_s)
            e_t /= np.linalg.norm(e_t)
            normal = np.cross(e_t, e_s)
            rel = plant.corners_m[b.module_indices] - o  # (M, 4, 3)
            s_all, t_all = rel @ e_s, rel @ e_t
            slope = float(t_all.max())
            bench_len = float(s_all.max())
            n_cols = b.n_cols
            col_left = []
            for c in range(n_cols):
                idx = b.grid[:, c]
                idx = idx[idx >= 0]
                col_left.append(float(((plant.corners_m[idx] - o) @ e_s).min()))
            starts = list(range(0, n_cols, _CHUNK_COLS))
            gain_f = light.gain(normal)
            gain_b = light.gain(-normal)
            for k, c0 in enumerate(starts):
                c1 = min(c0 + _CHUNK_COLS, n_cols)
                s0 = col_left[c0]
                s1 = col_left[c1] if c1 < n_cols else bench_len
                idx = b.grid[:, c0:c1].ravel()
                idx = idx[idx >= 0]
                rects = []
                for i in idx:
                    cs = (plant.corners_m[i] - o) @ e_s - s0
                    ct = (plant.corners_m[i] - o) @ e_t
                    m = plant.modules[i]
                    rects.append(tx.ModuleRect(round(float(cs.min()), 4), round(float(ct.min()), 4),
                                               round(float(cs.max()), 4), round(float(ct.max()), 4),
                                               m.height_m >= m.width_m))
                corners = np.array([o + e_s * s0, o + e_s * s1, o + e_s * s1 + e_t * slope, o + e_s * s0 + e_t * slope])
                mtype = plant.modules[idx[0]].type if idx.size else "default"
                variant = (serial * 7 + k) % 3
                key = (mtype, round(s1 - s0, 4), round(slope, 4), tuple(rects), variant, round(gain_f, 3))
                chunks.append(_Chunk(serial, o + e_s * s0, e_s, e_t, s1 - s0, slope, normal, corners, idx,
                                     key, tuple(rects), mtype, gain_f, gain_b))
        self._chunks = chunks
        self._chunk_corners = np.array([c.corners_m for c in chunks])  # (C, 4, 3)
        self._chunk_centers = self._chunk_corners.mean(axis=1)
        self._chunk_normals = np.array([c.normal for c in chunks])
        self._module_chunk = np.full(len(plant), -1, int)
        for ci, c in enumerate(chunks):
            self._module_chunk[c.modules] = ci

    # ------------------------------------------------------------------ textures
    def _tex_key(self, chunk: _Chunk, front: bool) -> tuple:
        """Cache key of a chunk's texture (chunks with equal layout, type, variant and gain share it)."""
        return (chunk.tex_key if front else ("back", round(chunk.length_m, 4), round(chunk.slope_m, 4),
                                             round(chunk.gain_back, 3)))

    def _base_texture(self, chunk: _Chunk, front: bool) -> np.ndarray:
        """Full-resolution texture of a chunk (texel `_BASE_TEXEL_M`, centres on the edges)."""
        if front:
            seed = hash((self.world.appearance.texture_seed, chunk.tex_key[4])) & 0x7FFFFFFF
            return tx.bench_texture(list(chunk.rects), chunk.length_m, chunk.slope_m, _BASE_TEXEL_M,
                                    chunk.module_type, chunk.gain_front, seed)
        return tx.back_texture(chunk.length_m, chunk.slope_m, _BASE_TEXEL_M, chunk.gain_back)

    def _texture(self, chunk: _Chunk, front: bool, level: int) -> tuple[np.ndarray, float, float, float, float]:
        """Mip level of a chunk texture and its affine texel->plane map (a_s, b_s, a_t, b_t):
        texel (x, y) sits at s = a_s x + b_s, t = a_t y + b_t (levels built on first use, cached)."""
        key = self._tex_key(chunk, front)
        levels = self._tex_cache.get(key)
        if levels is None:
            base = self._base_texture(chunk, front)
            if base.dtype == np.uint8 and base.ndim == 3 and base.shape[2] == 3:
                # BGR textures kept as BGRA: OpenCV's 4-channel warp is ~20 % faster than the
                # 3-channel one (same per-channel values); `_draw_benches` drops the 4th channel
                base = cv2.cvtColor(base, cv2.COLOR_BGR2BGRA)
            levels = [(base, chunk.length_m / (base.shape[1] - 1), 0.0, chunk.slope_m / (base.shape[0] - 1), 0.0)]
            self._tex_cache[key] = levels
        while len(levels) <= level:
            base = levels[0][0]
            h0, w0 = base.shape[:2]
            k = 2 ** len(levels)
            w1, h1 = max(2, int(round((w0 - 1) / k)) + 1), max(2, int(round((h0 - 1) / k)) + 1)
            img = cv2.resize(base, (w1, h1), interpolation=cv2.INTER_AREA)
            sx, sy = w0 / w1, h0 / h1
            t0s, t0t = levels[0][1], levels[0][3]
            # INTER_AREA: dst centre x <-> src centre (x + 0.5) * scale - 0.5
            levels.append((img, sx * t0s, (0.5 * sx - 0.5) * t0s, sy * t0t, (0.5 * sy - 0.5) * t0t))
        return levels[level]

    # ------------------------------------------------------------------ geometry
    def _canvas_project(self, pose: Pose, pts_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pinhole canvas pixels (N, 2) and depth (N,)."""
        pc = (np.asarray(pts_m, float).reshape(-1, 3) - pose.position_m) @ pose.r_world_from_cam
        z = pc[:, 2]
        zs = np.where(np.abs(z) < 1e-9, 1e-9, z)
        u = self._kc[0, 0] * pc[:, 0] / zs + self._kc[0, 2]
        v = self._kc[1, 1] * pc[:, 1] / zs + self._kc[1, 2]
        return np.stack([u, v], axis=1), z

    def _visible_chunks(self, pose: Pose) -> tuple[list[int], np.ndarray]:
        """Chunk indices in painter's order (far to near) that can touch the canvas, and their canvas quads."""
        px, z = self._canvas_project(pose, self._chunk_corners.reshape(-1, 3))
        px = px.reshape(-1, 4, 2)
        z = z.reshape(-1, 4)
        ok = (z > _NEAR_M).all(axis=1)
        ok &= (px[..., 0].max(axis=1) >= 0) & (px[..., 0].min(axis=1) <= self._cw - 1)
        ok &= (px[..., 1].max(axis=1) >= 0) & (px[..., 1].min(axis=1) <= self._ch - 1)
        idx = np.flatnonzero(ok)
        d = np.linalg.norm(self._chunk_centers[idx] - pose.position_m, axis=1)
        order = idx[np.argsort(-d, kind="stable")]
        return [int(i) for i in order], px

    def _bench_mask(self, pose: Pose, order: list[int], quads_px: np.ndarray,
                    box: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """(canvas H, W) uint16: bench serial of the nearest bench at each canvas pixel (0 = none).

        With `box` = (x0, y0, x1, y1) only that part of the canvas, (y1 - y0, x1 - x0).
        """
        x0, y0, x1, y1 = (0, 0, self._cw, self._ch) if box is None else box
        mask = np.zeros((y1 - y0, x1 - x0), np.uint16)
        for ci in order:
            q = quads_px[ci]
            if box is not None and (q[:, 0].max() < x0 - 1 or q[:, 0].min() > x1 or q[:, 1].max() < y0 - 1
                                    or q[:, 1].min() > y1):
                continue
            pts = (np.round(q * 16).astype(np.int32) - (16 * x0, 16 * y0)).astype(np.int32)
            cv2.fillConvexPoly(mask, pts, int(self._chunks[ci].serial), lineType=cv2.LINE_8, shift=4)
        return mask

    # ------------------------------------------------------------------ drawing
    def _ground_blocks(self, order: list[int], quads_px: np.ndarray) -> tuple[list, list]:
        """Where the ground must be computed: the parts not hidden under the benches.

        A canvas pixel outside every drawn bench quad (the same rasterised outline
        `_draw_benches` copies in under) shows the ground; its 2x upscale reads two half-canvas
        columns and rows around it. Per band of `_REMAP_BAND_ROWS` half rows this returns the
        runs of half-canvas columns those pixels need, for the upscale (`up`) and, grown by one
        pixel and by the neighbouring bands' needs, for the half-resolution lookup (`half`).

        Returns
        -------
        up, half : per band, a list of (x0, x1) half-canvas column runs (exclusive ends)
        """
        gw, gh, band = self._gw, self._gh, _REMAP_BAND_ROWS
        n_bands = (gh + band - 1) // band
        full = [(0, gw)]
        if not order:
            return [full] * n_bands, [full] * n_bands
        cover = self._cover
        cover.fill(0)
        for ci in order:
            cv2.fillConvexPoly(cover, np.round(quads_px[ci] * 16).astype(np.int32), 255, lineType=cv2.LINE_8,
                               shift=4)
        # per band of 2 * band canvas rows and per canvas column: 255 only when no ground pixel
        nb_full = self._ch // (2 * band)
        col_min = np.empty((n_bands, self._cw), np.uint8)
        col_min[:nb_full] = cover[:nb_full * 2 * band].reshape(nb_full, 2 * band, self._cw).min(axis=1)
        if nb_full < n_bands:
            col_min[nb_full:] = cv2.reduce(cover[nb_full * 2 * band:], 0, cv2.REDUCE_MIN)
        # shrink the union by a pixel (`_draw_benches` rasterises each quad in its own, canvas-
        # clipped box, which can differ from this whole-canvas fill by a pixel along clipped
        # edges): a 3x3 erosion followed by the band minimum is the band minimum over one more
        # canvas row above and below, then over the neighbouring columns; done that way on the
        # (bands, columns) minima instead of eroding the whole canvas (the same flags; the
        # unshrunk union serves the glare)
        r = 2 * band
        ext = col_min.copy()
        np.minimum(ext[1:], cover[r - 1::r][:n_bands - 1], out=ext[1:])  # last row of the band above
        below = cover[r::r]  # first row of the band below
        np.minimum(ext[:len(below)], below, out=ext[:len(below)])
        col_min = ext.copy()
        np.minimum(col_min[:, 1:], ext[:, :-1], out=col_min[:, 1:])
        np.minimum(col_min[:, :-1], ext[:, 1:], out=col_min[:, :-1])
        ground_col = col_min < 255  # (n_bands, cw)
        # half column h is read by canvas columns 2h - 1 .. 2h + 2
        need = np.zeros((n_bands + 2, gw + 2), bool)  # one empty band above/below, one empty column each side
        nk = need[1:-1, 1:-1]
        nk[:] = ground_col[:, 0::2] | ground_col[:, 1::2]
        nk[:, 1:] |= ground_col[:, 1:-1:2]
        nk[:, :-1] |= ground_col[:, 2::2]
        # the lookup of a band serves the upscale of its neighbours' edge rows and one column either side
        hn = need[:-2] | need[1:-1] | need[2:]
        hn = hn[:, :-2] | hn[:, 1:-1] | hn[:, 2:]
        return _runs_2d(nk), _runs_2d(hn)

    def _draw_ground(self, pose: Pose, canvas: np.ndarray, order: list[int] | None = None,
                     quads_px: np.ndarray | None = None) -> None:
        """Ground (and sky) into `canvas`; with the bench quads, only where the benches leave it visible."""
        app, light = self.world.appearance, self.world.lighting
        r_cw = pose.r_cam_from_world
        c = pose.position_m
        g = self.world.ground_z_m
        height = max(c[2] - g, 0.5)
        # mip level from the depth at the image centre
        fwd = pose.r_world_from_cam[:, 2]
        depth = height / max(-fwd[2], 0.05)
        footprint_m = 2.0 * depth / self.cam.fx  # half-resolution canvas
        level = 0
        while level + 1 < len(self._ground_levels) and app.ground_texel_m * 2 ** (level + 1) <= footprint_m:
            level += 1
        tex = self._ground_levels[level]
        tg = app.ground_texel_m * 2 ** level
        cols = np.stack([r_cw @ np.array([tg, 0.0, 0.0]), r_cw @ np.array([0.0, -tg, 0.0]),
                         r_cw @ (np.array([0.0, 0.0, g]) - c)], axis=1)
        h_inv = np.linalg.inv(self._kg @ cols)  # half-canvas pixel -> ground texel
        h_inv /= h_inv[2, 2] if abs(h_inv[2, 2]) > 1e-12 else 1.0
        hh = h_inv.astype(np.float32)
        # texel coordinates on a coarse grid (every 4th half-canvas pixel), interpolated (the
        # homography is smooth below the horizon), then wrapped into the tile
        gu, gv = self._gu, self._gv
        w = hh[2, 0] * gu + hh[2, 1] * gv + hh[2, 2]
        w = np.where(w > 1e-6, w, np.float32(1e-6))
        mxc = (hh[0, 0] * gu + hh[0, 1] * gv + hh[0, 2]) / w
        myc = (hh[1, 0] * gu + hh[1, 1] * gv + hh[1, 2]) / w
        size = (self._gw, self._gh)
        th, tw = tex.shape[:2]
        mx = cv2.resize(mxc, size, interpolation=cv2.INTER_LINEAR)
        my = cv2.resize(myc, size, interpolation=cv2.INTER_LINEAR)
        # wrapped into the tile; float maps (fixed-point ones, `cv2.convertMaps`, would be ~2 ms
        # faster but shift ground pixels by 1 DN, which moves the edge method's ppb corner error
        # across its test bound)
        _wrap_inplace(mx, tw)
        _wrap_inplace(my, th)
        if order is None:
            n_bands = (self._gh + _REMAP_BAND_ROWS - 1) // _REMAP_BAND_ROWS
            up_runs = half_runs = [[(0, self._gw)]] * n_bands
        else:
            up_runs, half_runs = self._ground_blocks(order, quads_px)
        half = self._half
        src = self._ground_padded[level]
        band = _REMAP_BAND_ROWS
        for k, runs in enumerate(half_runs):
            y0, y1 = k * band, min((k + 1) * band, self._gh)
            for x0, x1 in runs:
                cv2.remap(src, mx[y0:y1, x0:x1], my[y0:y1, x0:x1], cv2.INTER_LINEAR, dst=half[y0:y1, x0:x1],
                          borderMode=cv2.BORDER_REPLICATE)
        # shadows of the benches on the ground (one multiply: per-run multiplies measured slower,
        # ~6 us of call overhead per run and 50-80 runs)
        shade4 = self._ground_shade(pose)
        if shade4 is not None:
            cv2.multiply(half, shade4, dst=half, scale=1.0 / 255.0)
        # 2x upscale (INTER_LINEAR, pixel-centre aligned) block by block: a block of half-canvas
        # pixels [x0 - 1, x1 + 1) gives exactly the canvas pixels [2 x0, 2 x1) of the full resize
        gw, gh = self._gw, self._gh
        for k, runs in enumerate(up_runs):
            y0, y1 = k * band, min((k + 1) * band, gh)
            sy0, sy1 = max(y0 - 1, 0), min(y1 + 1, gh)
            for x0, x1 in runs:
                sx0, sx1 = max(x0 - 1, 0), min(x1 + 1, gw)
                blk = cv2.resize(half[sy0:sy1, sx0:sx1], (2 * (sx1 - sx0), 2 * (sy1 - sy0)),
                                 interpolation=cv2.INTER_LINEAR)
                cv2.cvtColor(blk[2 * (y0 - sy0):2 * (y1 - sy0), 2 * (x0 - sx0):2 * (x1 - sx0)], cv2.COLOR_BGRA2BGR,
                             dst=canvas[2 * y0:2 * y1, 2 * x0:2 * x1])
        # sky above (and haze near) the horizon: pixels whose ray does not go down enough
        up_c = r_cw @ np.array([0.0, 0.0, 1.0])
        eps = height / 1500.0
        a, b = up_c[0] / self.cam.fx, up_c[1] / self.cam.fy
        cc = up_c[2] - a * self._ccx - b * self._ccy + eps  # f(u, v) = a u + b v + cc; sky where f >= 0
        poly = _clip_halfplane([(0, 0), (self._cw, 0), (self._cw, self._ch), (0, self._ch)], a, b, cc)
        if len(poly) >= 3:
            cv2.fillConvexPoly(canvas, np.round(np.array(poly) * 16).astype(np.int32), app.sky_bgr, cv2.LINE_AA, shift=4)

    def _scratch_view(self, dtype: np.dtype, shape: tuple[int, ...]) -> np.ndarray:
        """A contiguous array of `shape` (at most canvas-sized) in a reused per-renderer buffer
        (one per dtype and channel count; the contents are whatever the last user left)."""
        nc = shape[2] if len(shape) == 3 else 1
        key = (np.dtype(dtype).str, nc)
        buf = self._scratch.get(key)
        if buf is None:
            buf = self._scratch[key] = np.empty(self._ch * self._cw * nc, dtype)
        return buf[:math.prod(shape)].reshape(shape)

    def _shadow_quads_px(self, pose: Pose, sun: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The benches' chunk quads projected along the unit sun vector `sun` onto the ground plane,
        then into the ground canvas: depth, u, v, each (chunks, 4) [m, px, px]; shared by the RGB
        and thermal ground shading."""
        corners = self._chunk_corners.reshape(-1, 3)
        shadow = corners - sun[None, :] * ((corners[:, 2] - self.world.ground_z_m) / sun[2])[:, None]
        pc = (shadow - pose.position_m) @ pose.r_world_from_cam
        z = pc[:, 2].reshape(-1, 4)
        u = (self._kg[0, 0] * pc[:, 0] / np.maximum(pc[:, 2], 1e-6) + self._kg[0, 2]).reshape(-1, 4)
        v = (self._kg[1, 1] * pc[:, 1] / np.maximum(pc[:, 2], 1e-6) + self._kg[1, 2]).reshape(-1, 4)
        return z, u, v

    def _ground_shade(self, pose: Pose) -> np.ndarray | None:
        """(half H, W, 4) uint8 shadow factor x 255 of the ground (the benches' shadows projected
        along the sun, anti-aliased and box-blurred), or None when nothing is shaded this frame.

        Rasterised and blurred in one channel (B, G and R get the same factor; the 4th channel,
        dropped later, gets 255), then spread to BGRA for the 4-channel multiply.
        """
        light = self.world.lighting
        s = light.sun
        if not (s[2] > 0.02 and self._shadow_factor < 0.999):
            return None
        z, u, v = self._shadow_quads_px(pose, s)
        ok = ((z > _NEAR_M).all(axis=1) & (u.max(axis=1) >= 0) & (u.min(axis=1) <= self._gw)
              & (v.max(axis=1) >= 0) & (v.min(axis=1) <= self._gh))
        polys = np.round(np.stack([u[ok], v[ok]], axis=2) * 16).astype(np.int32)  # (K, 4, 2)
        if not len(polys):
            return None
        val = int(round(255 * self._shadow_factor))
        shade = self._shade
        shade.fill(255)
        for poly in polys:
            cv2.fillConvexPoly(shade, poly, val, cv2.LINE_AA, shift=4)
        return cv2.cvtColor(cv2.blur(shade, (3, 3)), cv2.COLOR_GRAY2BGRA, dst=self._shade4)

    def _draw_benches(self, pose: Pose, canvas: np.ndarray, order: list[int], quads_px: np.ndarray) -> None:
        if not order:
            return
        r_cw = pose.r_cam_from_world
        c = pose.position_m
        fx = self.cam.fx
        # per-chunk boxes, sides and depths for all visible chunks at once (~12 numpy calls per
        # frame instead of per chunk); the boxes are the per-chunk ones exactly, sides and depths
        # up to rounding (it could only matter with the camera in a chunk's plane or a depth
        # exactly on a mip threshold)
        idx = np.asarray(order)
        q_all = quads_px[idx]
        bx0 = np.maximum(np.floor(q_all[:, :, 0].min(axis=1)), 0).astype(np.int64).tolist()
        by0 = np.maximum(np.floor(q_all[:, :, 1].min(axis=1)), 0).astype(np.int64).tolist()
        bx1 = np.minimum(np.ceil(q_all[:, :, 0].max(axis=1)) + 1, self._cw).astype(np.int64).tolist()
        by1 = np.minimum(np.ceil(q_all[:, :, 1].max(axis=1)) + 1, self._ch).astype(np.int64).tolist()
        front_all = (np.einsum("kj,kj->k", self._chunk_normals[idx], c - self._chunk_centers[idx]) > 0).tolist()
        depth_all = ((self._chunk_corners[idx] - c) @ pose.r_world_from_cam[:, 2]).min(axis=1).tolist()
        mask_buf = self._tile_mask
        chunk_tex = self._chunk_tex
        for k, ci in enumerate(order):
            x0, y0, x1, y1 = bx0[k], by0[k], bx1[k], by1[k]
            if x1 <= x0 or y1 <= y0:
                continue
            ch = self._chunks[ci]
            q = q_all[k]
            footprint_m = depth_all[k] / fx
            level = 0
            while level + 1 < _N_LEVELS and _BASE_TEXEL_M * 2 ** (level + 1) <= 0.9 * footprint_m:
                level += 1
            front = front_all[k]
            levels = chunk_tex.get((ci, front))  # the chunk's mip list (no hashing of its texture key)
            if levels is not None and level < len(levels):
                tex, a_s, b_s, a_t, b_t = levels[level]
            else:
                tex, a_s, b_s, a_t, b_t = self._texture(ch, front, level)
                chunk_tex[(ci, front)] = self._tex_cache[self._tex_key(ch, front)]
            origin = ch.origin_m + ch.e_s * b_s + ch.e_t * b_t
            m = np.stack([r_cw @ (ch.e_s * a_s), r_cw @ (ch.e_t * a_t), r_cw @ (origin - c)], axis=1)
            h = self._kc @ m
            # warp with a replicated border (OpenCV's fast path; BORDER_TRANSPARENT is several
            # times slower) only in bands clipped to the quad, then copy in under the quad's
            # rasterised outline (the same outline `_bench_mask` fills; rasterised over the whole
            # box: a polygon clipped to each band would rasterise a few edge pixels differently).
            # The tile, its BGR copy and the mask live in per-renderer buffers (no per-chunk
            # allocation, warm in the cache).
            bands = quad_bands(q, x0, y0, x1, y1, _BENCH_BAND_PX, 2.0)
            if not bands:
                continue
            ob = np.array(bands, np.int64)
            hbs = np.repeat(h[None], len(bands), axis=0)  # the homography of each band's own origin
            hbs[:, 0] -= ob[:, 0, None] * h[2]
            hbs[:, 1] -= ob[:, 1, None] * h[2]
            hw = (y1 - y0, x1 - x0)
            tile = self._scratch_view(tex.dtype, hw + tex.shape[2:])
            for (ux0, uy0, ux1, uy1), hb in zip(bands, hbs):
                cv2.warpPerspective(tex, hb, (ux1 - ux0, uy1 - uy0), dst=tile[uy0 - y0:uy1 - y0, ux0 - x0:ux1 - x0],
                                    flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            mask = mask_buf[:hw[0] * hw[1]].reshape(hw)
            mask.fill(0)
            pts = (np.round(q * 16).astype(np.int32) - (16 * x0, 16 * y0)).astype(np.int32)
            cv2.fillConvexPoly(mask, pts, 255, lineType=cv2.LINE_8, shift=4)
            if tile.shape[2] == 4 and canvas.shape[2] == 3:
                tile = cv2.cvtColor(tile, cv2.COLOR_BGRA2BGR, dst=self._scratch_view(tile.dtype, hw + (3,)))
            cv2.copyTo(tile, mask, canvas[y0:y1, x0:x1])

    def _draw_glare(self, pose: Pose, canvas: np.ndarray, bench_mask: np.ndarray | None, strength: float,
                    order: list[int] | None = None, quads_px: np.ndarray | None = None,
                    cover: np.ndarray | None = None) -> None:
        """Add the sun glare on module pixels: `cover` (uint8, 255 on the drawn bench quads) or
        `bench_mask`, or rasterised from `order` / `quads_px` inside the glare's box when both are None."""
        light = self.world.lighting
        if strength <= 0 or light.sun[2] <= 0:
            return
        g_c = pose.r_cam_from_world @ self._glare_dir
        if g_c[2] < 0.05:
            return
        u_g = self._kc[0, 0] * g_c[0] / g_c[2] + self._kc[0, 2]
        v_g = self._kc[1, 1] * g_c[1] / g_c[2] + self._kc[1, 2]
        sig = np.radians(light.glare_sigma_deg)
        # the halo 0.3 S exp(-a^2 / (2 (3 sig)^2)) falls below 1.5 DN at this angle
        a_max = 3.0 * sig * np.sqrt(2.0 * np.log(max(0.3 * strength / 1.5, 1.0001)))
        rad_px = self.cam.fx * np.tan(min(a_max, 1.2)) / g_c[2]
        x0, x1 = int(max(u_g - rad_px, 0)), int(min(u_g + rad_px, self._cw))
        y0, y1 = int(max(v_g - rad_px, 0)), int(min(v_g + rad_px, self._ch))
        if x1 - x0 < 2 or y1 - y0 < 2:
            return
        # evaluate the smooth blob on a coarse grid (every 8 px) and upsample
        step = 8
        xs = np.linspace(x0, x1 - 1, max((x1 - x0) // step, 2), dtype=np.float32)
        ys = np.linspace(y0, y1 - 1, max((y1 - y0) // step, 2), dtype=np.float32)
        dx = ((xs - self._kc[0, 2]) / self._kc[0, 0])[None, :]
        dy = ((ys - self._kc[1, 2]) / self._kc[1, 1])[:, None]
        cosang = (dx * g_c[0] + dy * g_c[1] + g_c[2]) / np.sqrt(dx * dx + dy * dy + 1.0)
        ang2 = 2.0 * (1.0 - np.clip(cosang, -1, 1))  # ~ angle^2 for small angles
        blob = strength * (np.exp(-ang2 / (2 * sig * sig)) + 0.3 * np.exp(-ang2 / (2 * (3 * sig) ** 2)))
        blob = cv2.resize(np.clip(blob, 0, 255).astype(np.uint8), (x1 - x0, y1 - y0), interpolation=cv2.INTER_LINEAR)
        if cover is not None:  # the union of the drawn quads (255), rasterised for the ground this frame
            on_modules = cover[y0:y1, x0:x1]
        else:
            roi_mask = (bench_mask[y0:y1, x0:x1] if bench_mask is not None
                        else self._bench_mask(pose, order, quads_px, (x0, y0, x1, y1)))
            on_modules = (roi_mask > 0).astype(np.uint8)
        roi = canvas[y0:y1, x0:x1]
        cv2.add(roi, cv2.merge([blob, blob, blob]), dst=roi, mask=on_modules)

    # ------------------------------------------------------------------ public API
    def render(self, pose: Pose, *, t_s: float = 0.0, exposure: float = 1.0,
               motion_blur_px: tuple[float, float] = (0.0, 0.0), noise: bool = True,
               glare: bool = True) -> np.ndarray:
        """Render the TRUE plant seen from `pose` (T_world_from_cam, truth frame).

        Parameters
        ----------
        pose : camera pose in the truth world frame
        t_s : frame time [s] (selects the noise pattern; same seed + pose + t_s = same frame)
        exposure : exposure multiplier on top of the world's lighting exposure [-]
        motion_blur_px : blur extent (dx, dy) in image pixels during the exposure [px]
        noise : add sensor noise
        glare : draw the sun reflection

        Returns
        -------
        (H, W, 3) BGR uint8 image (distorted, like the real camera)
        """
        img, _ = self._render(pose, t_s, exposure, motion_blur_px, noise, glare, truth=False)
        return img

    def render_with_truth(self, pose: Pose, *, t_s: float = 0.0, exposure: float = 1.0,
                          motion_blur_px: tuple[float, float] = (0.0, 0.0), noise: bool = True, glare: bool = True,
                          masks: bool = False) -> tuple[np.ndarray, RenderTruth]:
        """`render` and `render_truth` in one pass (shares the geometry work)."""
        img, mask_data = self._render(pose, t_s, exposure, motion_blur_px, noise, glare, truth=True)
        order, quads, bench_mask = mask_data
        return img, self._truth(pose, order, quads, bench_mask, masks)

    def render_truth(self, pose: Pose, masks: bool = False) -> RenderTruth:
        """Visible modules and bench gaps (DESIGN.md visible.csv / gaps.csv) and optional masks."""
        order, quads = self._visible_chunks(pose)
        bench_mask = self._bench_mask(pose, order, quads)
        return self._truth(pose, order, quads, bench_mask, masks)

    def _render(self, pose, t_s, exposure, motion_blur_px, noise, glare, truth):
        if not (exposure > 0):
            raise ValueError(f"exposure = {exposure} must be > 0")
        canvas = self._canvas
        order, quads = self._visible_chunks(pose)
        self._draw_ground(pose, canvas, order, quads)
        self._draw_benches(pose, canvas, order, quads)
        bench_mask = self._bench_mask(pose, order, quads) if truth else None
        if glare:
            self._draw_glare(pose, canvas, bench_mask, self.world.lighting.glare_strength, order, quads,
                             cover=self._cover if order else None)
        img = remap_banded(canvas, self._map1, self._map2, cv2.INTER_LINEAR, cv2.BORDER_REPLICATE)
        bx, by = float(motion_blur_px[0]), float(motion_blur_px[1])
        if np.hypot(bx, by) >= 1.0:
            img = cv2.filter2D(img, -1, _line_kernel(bx, by), borderType=cv2.BORDER_REFLECT)
        gain = exposure * self.world.lighting.exposure
        img = cv2.multiply(img, self._vignette, scale=gain / 255.0)
        if noise and self._noise_sigma > 0:
            rng = np.random.default_rng([self.seed, int(round(float(t_s) * 1e6)) & 0xFFFFFFFFFFFF])
            ox, oy = rng.integers(0, _NOISE_PAD, 2)
            h, w = self.cam.height, self.cam.width
            cv2.add(img, self._noise_pos[oy:oy + h, ox:ox + w], dst=img)
            cv2.subtract(img, self._noise_neg[oy:oy + h, ox:ox + w], dst=img)
        return img, ((order, quads, bench_mask) if truth else None)

    def _truth(self, pose: Pose, order: list[int], quads: np.ndarray, bench_mask: np.ndarray,
               masks: bool) -> RenderTruth:
        plant = self.world.truth
        cam = self.cam
        cand = plant.modules_in_frustum(cam, pose)
        if order:
            cand = cand[np.isin(self._module_chunk[cand], order)]
        vis_idx = np.zeros(0, int)
        if cand.size:
            # 5x5 grid of points inset 3 % inside each candidate module
            g = np.linspace(0.03, 0.97, 5)
            a, b = np.meshgrid(g, g)
            a, b = a.ravel(), b.ravel()
            cm = plant.corners_m[cand]  # (K, 4, 3)
            top = cm[:, 0, None, :] * (1 - a)[None, :, None] + cm[:, 1, None, :] * a[None, :, None]
            bot = cm[:, 3, None, :] * (1 - a)[None, :, None] + cm[:, 2, None, :] * a[None, :, None]
            pts = top * (1 - b)[None, :, None] + bot * b[None, :, None]  # (K, 25, 3)
            px, _ = self._canvas_project(pose, pts.reshape(-1, 3))
            ui = np.clip(np.round(px[:, 0]).astype(int), 0, self._cw - 1)
            vi = np.clip(np.round(px[:, 1]).astype(int), 0, self._ch - 1)
            seen = bench_mask[vi, ui].reshape(len(cand), -1)
            own = np.array([self._chunks[self._module_chunk[i]].serial for i in cand])
            vis_idx = cand[(seen == own[:, None]).all(axis=1)]
        corners_px = np.zeros((0, 4, 2))
        if vis_idx.size:
            corners_px, _ = project_points(cam, pose, plant.corners_m[vis_idx].reshape(-1, 3))
            corners_px = corners_px.reshape(-1, 4, 2)
        vis_set = set(int(i) for i in vis_idx)
        gaps = []
        for gp in plant.bench_gaps():
            ga = plant.bench(gp.row, gp.bench_a).grid[:, -1]
            gb = plant.bench(gp.row, gp.bench_b).grid[:, 0]
            ends = [int(i) for i in np.concatenate([ga, gb]) if i >= 0]
            if not ends or not all(i in vis_set for i in ends):
                continue
            p, z = project_points(cam, pose, gp.center_m[None, :])
            if z[0] > 0 and inside_image(cam, p)[0]:
                gaps.append(GapTruth(gp.row, gp.bench_a, gp.bench_b, float(p[0, 0]), float(p[0, 1])))
        inst = rows = None
        if masks:
            inst_c = np.zeros((self._ch, self._cw), np.uint16)
            row_c = np.zeros((self._ch, self._cw), np.uint8)
            mod_px, _ = self._canvas_project(pose, plant.corners_m.reshape(-1, 3))
            mod_px = mod_px.reshape(-1, 4, 2)
            for ci in order:
                cv2.fillConvexPoly(row_c, np.round(quads[ci] * 16).astype(np.int32), 255, cv2.LINE_8, shift=4)
                for i in self._chunks[ci].modules:
                    cv2.fillConvexPoly(inst_c, np.round(mod_px[i] * 16).astype(np.int32), int(i) + 1, cv2.LINE_8, shift=4)
            row_c[inst_c > 0] = 255  # the union of module quads is always inside the row area
            mx, my = self._map_f
            inst = cv2.remap(inst_c, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            rows = cv2.remap(row_c, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return RenderTruth(vis_idx, tuple(plant.ids[i] for i in vis_idx), corners_px, tuple(gaps), inst, rows)


def _runs_2d(flags: np.ndarray, min_gap: int = 8) -> list[list[tuple[int, int]]]:
    """Per row of a 2-D bool array, the (start, end) runs of True (exclusive ends), merging runs
    separated by fewer than `min_gap` False."""
    n, w = flags.shape
    pad = np.zeros((n, w + 2), np.int8)
    pad[:, 1:-1] = flags
    d = np.diff(pad, axis=1)
    rs, cs = np.nonzero(d == 1)
    _, ce = np.nonzero(d == -1)  # same row order, one end per start
    out: list[list[tuple[int, int]]] = [[] for _ in range(n)]
    for r, a, b in zip(rs.tolist(), cs.tolist(), ce.tolist()):
        row = out[r]
        if row and a - row[-1][1] < min_gap:
            row[-1] = (row[-1][0], b)
        else:
            row.append((a, b))
    return out

def _wrap_inplace(a: np.ndarray, period: int) -> None:
    """a <- a mod period for a float32 array, in place (a - floor(a / period) * period)."""
    t = np.multiply(a, np.float32(1.0 / period))
    np.floor(t, out=t)
    t *= np.float32(period)
    np.subtract(a, t, out=a)


def remap_banded(src: np.ndarray, map1: np.ndarray, map2: np.ndarray | None, interpolation: int,
                 border_mode: int, dst: np.ndarray | None = None, band_rows: int = _DISTORT_BAND_ROWS) -> np.ndarray:
    """`cv2.remap` done in horizontal bands of `band_rows` output rows.

    Pixel-identical to one `cv2.remap` call (each output pixel depends only on its own map
    entry); the narrow bands keep the touched source rows in the cache, which on one core is
    about twice as fast for a full-HD frame.
    """
    import cv2

    h = map1.shape[0]
    if dst is None:
        dst = np.empty((h, map1.shape[1]) + src.shape[2:], src.dtype)
    for y in range(0, h, band_rows):
        y1 = min(y + band_rows, h)
        cv2.remap(src, map1[y:y1], None if map2 is None else map2[y:y1], interpolation, dst=dst[y:y1],
                  borderMode=border_mode)
    return dst


def quad_bands(quad_px: np.ndarray, x0: int, y0: int, x1: int, y1: int, band_px: int,
               margin_px: float) -> list[tuple[int, int, int, int]]:
    """Split the box [x0, x1) x [y0, y1) of a convex quad into bands clipped to the quad.

    Bands are strips of rows when the box is wider than tall and strips of columns otherwise,
    `band_px` thick; each band's extent across is the quad's extent over the band, grown by
    `margin_px`. Together the bands cover every pixel within `margin_px` of the quad and far
    fewer pixels outside it than the box.

    Parameters
    ----------
    quad_px : (4, 2) convex quad [px]
    x0, y0, x1, y1 : the clipped bounding box (exclusive ends) [px]
    band_px : band thickness [px]
    margin_px : growth of the quad in every direction [px]

    Returns
    -------
    list of (bx0, by0, bx1, by1) boxes (exclusive ends) inside the given box
    """
    # plain Python over ~10 bands x 4 edges (numpy on arrays this small measured 2x slower); per
    # edge what every band reuses, and edges more than a pixel outside a band's slab skipped
    # before the division (the kept edges give the same floats as clipping every edge)
    q = np.asarray(quad_px, float).tolist()
    rows = (x1 - x0) >= (y1 - y0)
    if not rows:  # work in transposed coordinates
        q = [(v, u) for u, v in q]
        x0, y0, x1, y1 = y0, x0, y1, x1
    edges = []  # (ax, ay, bx - ax, by - ay, horizontal, y range) of the 4 edges pa -> pb
    for i in range(4):
        (ax, ay), (bx, by) = q[i], q[(i + 1) % 4]
        dy = by - ay
        edges.append((ax, ay, bx - ax, dy, abs(dy) < 1e-9, min(ay, by), max(ay, by)))
    floor, ceil, inf = math.floor, math.ceil, math.inf
    out = []
    for start in range(y0, y1, band_px):
        end = min(start + band_px, y1)
        lo, hi = start - margin_px, end - 1 + margin_px
        xmin, xmax = inf, -inf
        for ax, ay, ex, dy, flat, ylo, yhi in edges:
            if flat:  # horizontal edge: in the slab or not
                if not (lo <= ay <= hi):
                    continue
                t0, t1 = 0.0, 1.0
            else:
                if yhi < lo - 1.0 or ylo > hi + 1.0:  # clearly outside the slab: t outside [0, 1]
                    continue
                ta, tb = (lo - ay) / dy, (hi - ay) / dy
                if ta > tb:
                    ta, tb = tb, ta
                if tb < 0.0 or ta > 1.0:
                    continue
                t0 = 0.0 if ta < 0.0 else (1.0 if ta > 1.0 else ta)
                t1 = 0.0 if tb < 0.0 else (1.0 if tb > 1.0 else tb)
            xa, xb = ax + t0 * ex, ax + t1 * ex
            if xa < xmin:
                xmin = xa
            if xb < xmin:
                xmin = xb
            if xa > xmax:
                xmax = xa
            if xb > xmax:
                xmax = xb
        if xmax < xmin:
            continue
        bx0 = max(floor(xmin - margin_px), x0)
        bx1 = min(ceil(xmax + margin_px) + 1, x1)
        if bx1 > bx0:
            out.append((bx0, start, bx1, end) if rows else (start, bx0, end, bx1))
    return out


def _clip_halfplane(poly: list, a: float, b: float, c: float) -> list:
    """Sutherland-Hodgman: the part of a convex polygon where a*u + b*v + c >= 0."""
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        fp, fq = a * p[0] + b * p[1] + c, a * q[0] + b * q[1] + c
        if fp >= 0:
            out.append(p)
        if (fp >= 0) != (fq >= 0):
            t = fp / (fp - fq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def _line_kernel(dx: float, dy: float) -> np.ndarray:
    """Normalised linear motion-blur kernel of extent (dx, dy) [px]."""
    n = int(np.ceil(max(abs(dx), abs(dy)))) | 1
    n = max(n, 3)
    k = np.zeros((n, n), np.float32)
    c = (n - 1) / 2.0
    steps = max(int(np.ceil(np.hypot(dx, dy) * 4)), 2)
    for t in np.linspace(-0.5, 0.5, steps):
        x, y = c + t * dx, c + t * dy
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        fx, fy = x - x0, y - y0
        for (xx, yy, w) in ((x0, y0, (1 - fx) * (1 - fy)), (x0 + 1, y0, fx * (1 - fy)),
                            (x0, y0 + 1, (1 - fx) * fy), (x0 + 1, y0 + 1, fx * fy)):
            if 0 <= xx < n and 0 <= yy < n:
                k[yy, xx] += w
    return k / k.sum()
