"""Synthetic datasets: paper-like flight folders (Table 1 replicas + a held-out set) and a
domain-randomised detector training set. Formats: DESIGN.md and docs/datasets.md.

- ``ppa1``: row of 3 benches, 154 modules, 2 lines portrait, 12 m, 0.8 m/s, 3 fps, 327 frames
- ``ppa2``: 10 benches, 462 modules, light and dark benches, 23 m, 3.8 m/s, 15 fps, 1083 frames,
  the specular sun reflection in view (near the right image border, sweeping inwards mid-flight)
- ``ppb``: 2 benches, 350 modules in 5 landscape lines, 14 m, 1.8 m/s, 6 fps, 378 frames
- ``heldout``: another plant (3 lines, 30 deg tilt, dark modules, gravel), seeds, light and view,
  used by nobody for tuning

The truth plant of ppa1/ppa2/ppb is ``missions/<name>.geojson`` when it exists (so the dataset
and the mission agree), else the same layout built here with `generate_layout`.
"""

from __future__ import annotations

import csv
import json
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from inspector.camera import CameraModel, h20t_wide_1080p, look_at
from inspector.errors import InspectorError
from inspector.geo import enu_to_ned
from inspector.plant import LayoutSpec, Plant, generate_layout, load_plant
from inspector.record import FlightFolderWriter, TelemetrySample

from sitl.render import Renderer
from sitl.trajectory import InspectionPass, ScriptedInspection
from sitl.world import Appearance, GnssErrorModel, Lighting, World

MISSIONS_DIR = Path(__file__).resolve().parents[1] / "missions"
TELEMETRY_HZ = 10.0
EXPOSURE_TIME_S = 1.0 / 250.0


def _row_len(cols, spec: LayoutSpec) -> float:
    return sum(n * spec.module_width_m + (n - 1) * spec.module_gap_m for n in cols) + (len(cols) - 1) * spec.bench_gap_m


def _centred(spec: LayoutSpec) -> LayoutSpec:
    full = max(_row_len(r, spec) for r in spec.benches_cols)
    offs = tuple((full - _row_len(r, spec)) / 2 + (spec.row_offsets_m[i] if i < len(spec.row_offsets_m) else 0.0)
                 for i, r in enumerate(spec.benches_cols))
    depth = (len(spec.benches_cols) - 1) * spec.row_pitch_m
    return replace(spec, row_offsets_m=offs, first_row_origin_m=(-full / 2, -depth / 2, 0.0))


def _typed(plant: Plant, type_of) -> Plant:
    return Plant(plant.info, [replace(m, type=type_of(m)) for m in plant.modules])


def _ppa1_plant() -> Plant:
    row = (26, 26, 25)
    spec = LayoutSpec(benches_cols=(row,) * 3, row_pitch_m=7.5, row_offsets_m=(0.6, 0.0, -0.4),
                      terrain_amplitude_m=0.3, terrain_wavelength_m=90.0, type_pattern=("light",))
    return generate_layout(_centred(spec), "ppa1", (14.4012, 50.1034, 300.0))


def _ppa2_plant() -> Plant:
    row = (23, 23, 23, 23, 24, 23, 23, 23, 23, 23)
    spec = LayoutSpec(benches_cols=(row,) * 3, row_pitch_m=7.5, row_offsets_m=(-0.5, 0.0, 0.7),
                      terrain_amplitude_m=0.6, terrain_wavelength_m=150.0)
    plant = generate_layout(_centred(spec), "ppa2", (14.4493, 50.0821, 310.0))
    return _typed(plant, lambda m: "light" if m.bench < 5 else "dark")


def _ppb_plant() -> Plant:
    row = (35, 35)
    spec = LayoutSpec(benches_cols=(row,) * 3, lines_per_bench=5, orientation="landscape", row_pitch_m=10.5,
                      row_offsets_m=(0.8, 0.0, -1.1), bench_gap_m=1.4, tilt_deg=20.0, terrain_amplitude_m=0.3,
                      terrain_wavelength_m=90.0)
    return generate_layout(_centred(spec), "ppb", (14.3826, 50.1187, 295.0))


def _heldout_plant() -> Plant:
    row = (18, 18, 18, 17)
    spec = LayoutSpec(benches_cols=(row,) * 4, lines_per_bench=3, row_pitch_m=9.0, tilt_deg=30.0,
                      azimuth_deg=170.0, bench_gap_m=0.9, module_long_m=1.722, module_short_m=1.134,
                      row_offsets_m=(0.3, -0.4, 0.0, 0.5), terrain_amplitude_m=0.4, type_pattern=("dark", "dark", "light"))
    return generate_layout(_centred(spec), "heldout", (16.61, 49.19, 250.0))


@dataclass(frozen=True, slots=True)
class DatasetDef:
    """A paper-like flight dataset definition (Table 1)."""

    name: str
    make_plant: Callable[[], Plant]
    inspected_row: int
    distance_m: float
    max_speed_m_s: float
    fps: float
    n_frames: int
    sun_az_deg: float
    sun_el_deg: float
    ground_kind: str
    seed: int
    elevation_deg: float = 45.0
    yaw_offset_deg: float = 25.0
    glare_at_px: tuple[float, float] | None = None  # put the sun reflection at this pixel (nominal view)
    glare_sigma_deg: float = 2.5
    glare_strength: float = 170.0
    notes: str = ""


DATASETS: dict[str, DatasetDef] = {
    "ppa1": DatasetDef("ppa1", _ppa1_plant, 1, 12.0, 0.8, 3.0, 327, 120.0, 52.0, "grass", 1,
                       notes="PPA1 replica: row of 3 benches, 154 modules, 2 lines portrait, 12 m, 0.8 m/s, 3 fps"),
    "ppa2": DatasetDef("ppa2", _ppa2_plant, 1, 23.0, 3.8, 15.0, 1083, 0.0, 0.0, "soil", 2,
                       elevation_deg=40.0, yaw_offset_deg=22.0, glare_at_px=(0.86, 0.55), glare_sigma_deg=4.0,
                       glare_strength=210.0,
                       notes="PPA2 replica: 10 benches, 462 modules, light+dark, 23 m, 3.8 m/s, 15 fps, sun reflection"),
    "ppb": DatasetDef("ppb", _ppb_plant, 1, 14.0, 1.8, 6.0, 378, 235.0, 45.0, "gravel", 3,
                      notes="PPB replica: 2 benches, 350 modules in 5 landscape lines, 14 m, 1.8 m/s, 6 fps"),
    "heldout": DatasetDef("heldout", _heldout_plant, 2, 17.0, 1.5, 5.0, 300, 150.0, 35.0, "gravel", 1001,
                          elevation_deg=50.0, yaw_offset_deg=-20.0,
                          notes="held-out: other plant, lighting, ground, module colours and tilt; never tune on it"),
}
FLIGHT_NAMES = tuple(DATASETS)


def truth_plant(d: DatasetDef) -> tuple[Plant, int]:
    """The dataset's truth plant and inspected row (missions/<name>.geojson + .toml when present)."""
    gj = MISSIONS_DIR / f"{d.name}.geojson"
    row = d.inspected_row
    if gj.exists():
        plant = load_plant(gj)
        tm = MISSIONS_DIR / f"{d.name}.toml"
        if tm.exists():
            try:
                rows = tomllib.loads(tm.read_text()).get("mission", {}).get("rows")
                if isinstance(rows, list) and rows and isinstance(rows[0], int) and rows[0] in plant.row_ids():
                    row = rows[0]
            except tomllib.TOMLDecodeError:
                pass
        return plant, row
    return d.make_plant(), row


def _lighting_for(d: DatasetDef, plant: Plant, traj: ScriptedInspection, cam: CameraModel) -> Lighting:
    kw = {"glare_sigma_deg": d.glare_sigma_deg, "glare_strength": d.glare_strength}
    if d.glare_at_px is None:
        return Lighting.from_sun_angles(d.sun_az_deg, d.sun_el_deg, **kw)
    # choose the sun so that the specular reflection sits at the requested pixel of the nominal view
    st = traj.state(0.5 * traj.duration_s)
    u, v = d.glare_at_px[0] * cam.width, d.glare_at_px[1] * cam.height
    ray_c = np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
    ray = st.pose.r_world_from_cam @ (ray_c / np.linalg.norm(ray_c))
    n = plant.row_normal(traj.p.row)
    r = -ray  # reflected sun direction leaving the module towards the camera
    s = 2 * float(n @ r) * n - r
    if s[2] < 0.1:
        raise InspectorError(f"dataset {d.name}: the requested glare pixel needs a sun below the horizon")
    return Lighting(sun_dir_enu=tuple(s), **kw)


def write_telemetry(w: FlightFolderWriter, plant: Plant, traj: ScriptedInspection, gnss: GnssErrorModel,
                    seed: int, t_end_s: float) -> None:
    """telemetry.csv at its own rate (TELEMETRY_HZ) over the flown span: GNSS fixes from the error
    model, attitude and gimbal angles with small seeded noise, as an autopilot log would have."""
    t_tel = np.arange(0.0, t_end_s + 1e-9 + 0.5 / TELEMETRY_HZ, 1.0 / TELEMETRY_HZ)
    p_true, v_true = traj.positions_velocities(t_tel)
    fixes = gnss.measure(t_tel, p_true, v_true)
    lon, lat, h = plant.frame.to_geodetic(fixes.enu_m)
    v_ned = enu_to_ned(fixes.vel_enu_m_s)
    att_rng = np.random.default_rng([seed, 0xA77])
    for i, t in enumerate(t_tel):
        st = traj.state(float(t))
        by, bp, br = st.body_deg
        gy, gp, gr = st.gimbal_deg
        e = att_rng.normal(0.0, 1.0, 6)
        w.add_telemetry(TelemetrySample(
            float(t), float(lat[i]), float(lon[i]), float(h[i]), float(v_ned[i, 0]), float(v_ned[i, 1]),
            float(v_ned[i, 2]), br + 0.2 * e[0], bp + 0.2 * e[1], (by + 0.5 * e[2]) % 360.0,
            gr + 0.05 * e[3], gp + 0.1 * e[4], (gy + 0.3 * e[5]) % 360.0))


def make_flight(name: str, out_dir: str | Path, seed: int | None = None, frames: int | None = None,
                overwrite: bool = False, progress: bool = True) -> Path:
    """Render a paper-like flight folder (DESIGN.md) with truth.

    Parameters
    ----------
    name : one of FLIGHT_NAMES
    out_dir : flight folder to write
    seed : world/noise/GNSS seed (default: the dataset's own)
    frames : render only the first N frames of the flight (default: the full flight)
    overwrite : replace an existing flight folder
    progress : show a rich progress bar

    Returns
    -------
    the flight folder path
    """
    if name not in DATASETS:
        raise InspectorError(f"unknown dataset {name!r}; valid names: {', '.join(list(DATASETS) + ['train'])}")
    d = DATASETS[name]
    seed = d.seed if seed is None else int(seed)
    n_total = d.n_frames
    n = n_total if frames is None else int(frames)
    if n < 1:
        raise InspectorError(f"--frames = {frames} must be >= 1")
    plant, row = truth_plant(d)
    cam = h20t_wide_1080p()
    duration = n_total / d.fps
    pass_ = InspectionPass(row=row, distance_m=d.distance_m, max_speed_m_s=d.max_speed_m_s, duration_s=duration,
                           elevation_deg=d.elevation_deg, yaw_offset_deg=d.yaw_offset_deg)
    traj = ScriptedInspection(plant, pass_, seed)
    light = _lighting_for(d, plant, traj, cam)
    world = World.random(plant, seed, Appearance(ground_kind=d.ground_kind, ground_seed=seed, texture_seed=seed), light)
    ren = Renderer(world, cam, seed=seed)
    gnss = GnssErrorModel(seed)
    out = Path(out_dir)
    rng = np.random.default_rng([seed, 0xE4])
    expo_ph = rng.uniform(0, 2 * np.pi, 2)

    with FlightFolderWriter(out, overwrite=overwrite) as w:
        w.write_meta(d.name, "sim", d.fps, inspected_row=row, notes=d.notes, seed=seed, frames=n,
                     frames_full=n_total, distance_m=d.distance_m, max_speed_m_s=d.max_speed_m_s,
                     generator="sitl.dataset.make_flight")
        w.write_camera(cam)
        w.write_plant(world.model)
        w.write_truth_file("offset.json", json.dumps(world.offset.to_json_dict(), indent=2))
        from inspector.plant import plant_to_geojson

        w.write_truth_file("plant_truth.geojson", json.dumps(plant_to_geojson(plant), separators=(",", ":")))
        w.ensure_truth_files()
        t_end = (n - 1) / d.fps
        write_telemetry(w, plant, traj, gnss, seed, t_end)
        with _progress(progress, f"{d.name}: rendering", n) as bar:
            for k in range(n):
                t = k / d.fps
                st = traj.state(t)
                img, truth = _render_frame(ren, cam, traj, st, t, expo_ph)
                w.add_frame(k, t, img)
                w.add_truth_pose(k, t, world.pose_in_model(st.pose))
                w.add_visible(k, truth.visible_ids, truth.visible_corners_px)
                w.add_gaps(k, truth.gaps)
                bar(1)
    return out


def _render_frame(ren: Renderer, cam: CameraModel, traj: ScriptedInspection, st, t: float, expo_ph):
    # motion blur: image motion of the look point during the exposure
    st2 = traj.state(t + EXPOSURE_TIME_S)
    look = st.pose.position_m + 10.0 * st.pose.r_world_from_cam[:, 2]
    from inspector.camera import project_points

    p1, _ = project_points(cam, st.pose, look[None])
    p2, _ = project_points(cam, st2.pose, look[None])
    blur = tuple((p2[0] - p1[0]).tolist())
    exposure = 1.0 + 0.06 * math.sin(2 * math.pi * 0.05 * t + expo_ph[0]) + 0.03 * math.sin(2 * math.pi * 0.31 * t + expo_ph[1])
    return ren.render_with_truth(st.pose, t_s=t, exposure=exposure, motion_blur_px=blur)


class _progress:
    """A rich progress bar (or nothing) used as `with _progress(on, text, total) as advance:`."""

    def __init__(self, on: bool, text: str, total: int) -> None:
        self.on, self.text, self.total = on, text, total
        self._p = None

    def __enter__(self):
        if not self.on:
            return lambda k=1: None
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

        self._p = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                           TimeRemainingColumn(), transient=False)
        self._p.start()
        task = self._p.add_task(self.text, total=self.total)
        return lambda k=1: self._p.advance(task, k)

    def __exit__(self, *exc) -> None:
        if self._p is not None:
            self._p.stop()


# --------------------------------------------------------------------------- training set

TRAIN_INDEX_COLUMNS = ("image", "mask", "rows", "scene", "n_modules", "distance_m", "elevation_deg",
                       "yaw_offset_deg", "ground", "sun_el_deg", "orientation", "lines", "tilt_deg")


def _random_plant(rng: np.random.Generator, name: str) -> Plant:
    portrait = bool(rng.random() < 0.65)
    lines = int(rng.choice([1, 2, 2, 2, 3, 4, 5] if portrait else [2, 3, 4, 5, 5]))
    n_rows = int(rng.integers(3, 6))
    rows = tuple(tuple(int(rng.integers(6, 22)) for _ in range(int(rng.integers(1, 4)))) for _ in range(n_rows))
    long_m = float(rng.uniform(1.6, 2.3))
    short_m = float(rng.uniform(0.95, 1.15))
    slope = lines * (long_m if portrait else short_m)
    types = [("light",), ("dark",), ("light", "dark"), ("dark", "light", "dark")][int(rng.integers(0, 4))]
    spec = LayoutSpec(benches_cols=rows, lines_per_bench=lines, orientation="portrait" if portrait else "landscape",
                      module_long_m=long_m, module_short_m=short_m, module_gap_m=float(rng.uniform(0.01, 0.04)),
                      bench_gap_m=float(rng.uniform(0.6, 2.5)),
                      row_pitch_m=float(slope * rng.uniform(1.3, 2.4) + 1.0), tilt_deg=float(rng.uniform(10, 35)),
                      azimuth_deg=float(rng.uniform(150, 210)), terrain_amplitude_m=float(rng.uniform(0, 0.6)),
                      row_offsets_m=tuple(float(v) for v in rng.uniform(-3, 3, n_rows)), type_pattern=types)
    return generate_layout(_centred(spec), name, (14.4, 50.1, 300.0))


def make_train_set(out_dir: str | Path, n_images: int, seed: int, size: tuple[int, int] = (960, 540),
                   views_per_scene: int = 8, progress: bool = True) -> Path:
    """Domain-randomised detector training images with instance and row-area masks.

    Writes images/NNNNNN.png (BGR, after a JPEG round trip), masks/NNNNNN.png (uint16 instance id =
    truth-plant module index + 1 of that scene, 0 = background), rows/NNNNNN.png (uint8, 255 inside
    any bench outline) and index.csv (docs/datasets.md).

    Parameters
    ----------
    out_dir : output folder (created)
    n_images : number of images
    seed : master seed
    size : (width, height) of the images [px]
    views_per_scene : images rendered per random plant/world (amortises the renderer setup)
    """
    if n_images < 1:
        raise InspectorError(f"--count = {n_images} must be >= 1")
    out = Path(out_dir)
    for sub in ("images", "masks", "rows"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 0x7EA1])
    cam = h20t_wide_1080p().scaled(*size)
    k = 0
    with open(out / "index.csv", "w", newline="") as f, _progress(progress, "train: rendering", n_images) as bar:
        wr = csv.writer(f)
        wr.writerow(TRAIN_INDEX_COLUMNS)
        scene = 0
        while k < n_images:
            plant = _random_plant(rng, f"train-{scene}")
            kind = str(rng.choice(["grass", "gravel", "soil"]))
            sun_az, sun_el = float(rng.uniform(90, 270)), float(rng.uniform(15, 70))
            light = Lighting.from_sun_angles(sun_az, sun_el, ambient=float(rng.uniform(0.4, 0.75)),
                                             sun_strength=float(rng.uniform(0.2, 0.7)),
                                             glare_strength=float(rng.uniform(0, 220)),
                                             glare_sigma_deg=float(rng.uniform(1.5, 6.0)))
            sc_seed = int(rng.integers(0, 2**31))
            world = World(plant, Appearance(ground_kind=kind, ground_seed=sc_seed, texture_seed=sc_seed), light)
            ren = Renderer(world, cam, seed=sc_seed, noise_sigma=float(rng.uniform(1.0, 6.0)))
            for _ in range(views_per_scene):
                if k >= n_images:
                    break
                row = int(rng.choice(plant.row_ids()))
                dist = float(rng.uniform(8, 35))
                el = float(rng.uniform(25, 80))
                yo = float(rng.uniform(-45, 45))
                b = plant.benches(row)
                ax = plant.row_axis(row)
                start, end = b[0].left_end_m, b[-1].right_end_m
                look = start + ax * rng.uniform(-5, float(np.linalg.norm(end - start)) + 5)
                n = plant.row_normal(row)
                face = np.array([n[0], n[1], 0.0]) / np.linalg.norm(n[:2])
                side = 1.0 if rng.random() < 0.9 else -1.0  # mostly from the front
                e, y = math.radians(el), math.radians(yo)
                to_cam = math.cos(e) * (math.cos(y) * side * face + math.sin(y) * ax) + np.array([0, 0, math.sin(e)])
                pose = look_at(look + dist * to_cam, look + rng.normal(0, 1.5, 3))
                roll = math.radians(rng.normal(0, 3))
                rc = np.array([[math.cos(roll), -math.sin(roll), 0], [math.sin(roll), math.cos(roll), 0], [0, 0, 1]])
                pose = type(pose)(pose.r_world_from_cam @ rc, pose.position_m)
                blur = tuple(float(v) for v in rng.normal(0, 1.5, 2)) if rng.random() < 0.5 else (0.0, 0.0)
                img, truth = ren.render_with_truth(pose, t_s=float(k), exposure=float(rng.uniform(0.7, 1.35)),
                                                   motion_blur_px=blur, masks=True)
                q = int(rng.integers(65, 96))
                ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])
                img = cv2.imdecode(enc, cv2.IMREAD_COLOR)
                name = f"{k:06d}.png"
                cv2.imwrite(str(out / "images" / name), img)
                cv2.imwrite(str(out / "masks" / name), truth.instance_mask)
                cv2.imwrite(str(out / "rows" / name), truth.row_mask)
                m0 = plant.modules[0]
                wr.writerow([f"images/{name}", f"masks/{name}", f"rows/{name}", scene,
                             int(np.count_nonzero(np.unique(truth.instance_mask))), round(dist, 2), round(el, 1),
                             round(yo, 1), kind, round(sun_el, 1), "portrait" if m0.height_m > m0.width_m else "landscape",
                             int(plant.lines_of.max()) + 1, round(m0.tilt_deg, 1)])
                f.flush()
                k += 1
                bar(1)
            scene += 1
    return out
