"""Thermal replicas of the paper-like flights and a thermal detector training set.

``ppa1-thermal``, ``ppa2-thermal``, ``ppb-thermal``: the same plants, scripted trajectories,
telemetry and GNSS errors as ``ppa1``/``ppa2``/``ppb`` (`sitl.dataset`), seen by the H20T
thermal camera on the same gimbal (`inspector.thermal.h20t_rig`). A thermal flight folder is a
DESIGN.md flight folder whose camera is the thermal one, plus radiometric frames (docs/thermal.md):

```
flight.toml               ... camera = "thermal", span_c, palette
camera.json               the thermal intrinsics (640x512)
thermal.json              radiometric scale, 8-bit view span/palette, the RGB rig
frames/NNNNNN.jpg         8-bit view (white-hot, fixed span) for the detectors
frames_radiometric/NNNNNN.png   uint16 centi-kelvin: T_C = DN * 0.01 - 273.15 (lossless PNG)
truth/poses.csv           T_model_from_thermal (thermal camera pose in the model frame)
truth/visible.csv, gaps.csv     in thermal pixels
truth/defects.csv         module_id,kind,delta_k,cells (sitl.thermal.defects_csv)
truth/thermal_conditions.json   ambient, wind, irradiance, per-module POA and nominal temperatures
```
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from inspector.camera import look_at
from inspector.errors import InspectorError
from inspector.plant import plant_to_geojson
from inspector.record import FlightFolderWriter
from inspector.thermal import dn_from_celsius, h20t_rig, h20t_thermal_640, thermal_view

from sitl import dataset as rgb
from sitl.render_thermal import ThermalRenderer
from sitl.thermal import ThermalConditions, ThermalWorld, defects_csv
from sitl.trajectory import InspectionPass, ScriptedInspection
from sitl.world import Appearance, GnssErrorModel, Lighting, World


@dataclass(frozen=True, slots=True)
class ThermalFlightDef:
    """A thermal replica: the RGB dataset it follows plus weather and defects."""

    name: str
    base: str
    ambient_c: float
    wind_m_s: float
    dni_w_m2: float
    defects_per_kind: int = 1
    palette: str = "white_hot"
    notes: str = ""


THERMAL_FLIGHTS: dict[str, ThermalFlightDef] = {
    "ppa1-thermal": ThermalFlightDef("ppa1-thermal", "ppa1", 24.0, 2.5, 860.0,
                                     notes="PPA1 thermal replica (paper appendix A: 3 benches, 431 frames)"),
    "ppa2-thermal": ThermalFlightDef("ppa2-thermal", "ppa2", 28.0, 3.5, 820.0, defects_per_kind=2,
                                     notes="PPA2 thermal replica: light+dark benches, sun reflection"),
    "ppb-thermal": ThermalFlightDef("ppb-thermal", "ppb", 19.0, 1.5, 780.0,
                                    notes="PPB thermal replica: 5 landscape lines"),
}
THERMAL_NAMES = tuple(THERMAL_FLIGHTS) + ("train-thermal",)


def display_span_c(tw: ThermalWorld) -> tuple[float, float]:
    """Fixed 8-bit span of a flight: from 3 K below ambient to 6 K above the median healthy module [degC]."""
    lo = tw.cond.ambient_c - 3.0
    hi = float(np.median(tw.modules.nominal_k)) - 273.15 + 6.0
    return lo, hi


def make_thermal_flight(name: str, out_dir: str | Path, seed: int | None = None, frames: int | None = None,
                        overwrite: bool = False, progress: bool = True) -> Path:
    """Render a thermal replica flight folder (module docstring) with truth and defects."""
    if name not in THERMAL_FLIGHTS:
        raise InspectorError(f"unknown thermal dataset {name!r}; valid names: {', '.join(THERMAL_NAMES)}")
    td = THERMAL_FLIGHTS[name]
    d = rgb.DATASETS[td.base]
    seed = d.seed if seed is None else int(seed)
    n_total = d.n_frames
    n = n_total if frames is None else int(frames)
    if n < 1:
        raise InspectorError(f"--frames = {frames} must be >= 1")
    plant, row = rgb.truth_plant(d)
    cam_rgb = rgb.h20t_wide_1080p()
    cam = h20t_thermal_640()
    rig = h20t_rig()
    pass_ = InspectionPass(row=row, distance_m=d.distance_m, max_speed_m_s=d.max_speed_m_s,
                           duration_s=n_total / d.fps, elevation_deg=d.elevation_deg, yaw_offset_deg=d.yaw_offset_deg)
    traj = ScriptedInspection(plant, pass_, seed)
    light = rgb._lighting_for(d, plant, traj, cam_rgb)
    world = World.random(plant, seed, Appearance(ground_kind=d.ground_kind, ground_seed=seed, texture_seed=seed), light)
    cond = ThermalConditions(ambient_c=td.ambient_c, wind_m_s=td.wind_m_s, dni_w_m2=td.dni_w_m2)
    tw = ThermalWorld.create(world, cond, seed=seed, defects_per_kind=td.defects_per_kind, defect_rows=[row])
    ren = ThermalRenderer(tw, cam, seed=seed)
    span = display_span_c(tw)
    gnss = GnssErrorModel(seed)
    out = Path(out_dir)
    with FlightFolderWriter(out, overwrite=overwrite) as w:
        w.write_meta(td.name, "sim", d.fps, inspected_row=row, notes=td.notes, seed=seed, frames=n,
                     frames_full=n_total, distance_m=d.distance_m, max_speed_m_s=d.max_speed_m_s,
                     generator="sitl.dataset_thermal.make_thermal_flight", camera="thermal",
                     span_c=[round(span[0], 2), round(span[1], 2)], palette=td.palette)
        w.write_camera(cam)
        w.write_plant(world.model)
        (out / "frames_radiometric").mkdir(exist_ok=True)
        (out / "thermal.json").write_text(json.dumps({
            "radiometric_dir": "frames_radiometric", "dtype": "uint16", "scale": "T_C = DN * 0.01 - 273.15",
            "k_per_dn": 0.01, "view_span_c": list(span), "view_palette": td.palette,
            "emissivity_setting": 1.0, "rig": rig.to_json_dict()}, indent=2))
        w.write_truth_file("offset.json", json.dumps(world.offset.to_json_dict(), indent=2))
        w.write_truth_file("plant_truth.geojson", json.dumps(plant_to_geojson(plant), separators=(",", ":")))
        w.write_truth_file("defects.csv", defects_csv(tw.defects))
        w.write_truth_file("thermal_conditions.json", json.dumps({
            "conditions": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cond).items()},
            "sun_dir_enu": list(light.sun_dir_enu),
            "module_poa_w_m2": {plant.ids[i]: round(float(v), 1) for i, v in enumerate(tw.modules.poa_w_m2)},
            "module_nominal_c": {plant.ids[i]: round(float(v) - 273.15, 3) for i, v in enumerate(tw.modules.nominal_k)},
        }))
        w.ensure_truth_files()
        rgb.write_telemetry(w, plant, traj, gnss, seed, (n - 1) / d.fps)
        with rgb._progress(progress, f"{td.name}: rendering", n) as bar:
            for k in range(n):
                t = k / d.fps
                pose_th = rig.thermal_pose(traj.state(t + rig.time_offset_s).pose)
                t_c, truth = ren.render_c_with_truth(pose_th, t_s=t)
                w.add_frame(k, t, thermal_view(t_c, span, td.palette))
                cv2.imwrite(str(out / "frames_radiometric" / f"{k:06d}.png"), dn_from_celsius(t_c))
                w.add_truth_pose(k, t, world.pose_in_model(pose_th))
                w.add_visible(k, truth.visible_ids, truth.visible_corners_px)
                w.add_gaps(k, truth.gaps)
                bar(1)
    return out


def make_thermal_train_set(out_dir: str | Path, n_images: int, seed: int, size: tuple[int, int] = (640, 512),
                           views_per_scene: int = 8, progress: bool = True) -> Path:
    """Domain-randomised thermal training images (8-bit views) with instance and row-area masks.

    Same folder format as `sitl.dataset.make_train_set` (images/, masks/, rows/, index.csv), plus
    radiometric/NNNNNN.png (uint16 centi-kelvin). Weather, defects, palette (mostly white-hot)
    and the display span (fixed or AGC) are randomised per image.
    """
    if n_images < 1:
        raise InspectorError(f"--count = {n_images} must be >= 1")
    out = Path(out_dir)
    for sub in ("images", "masks", "rows", "radiometric"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([seed, 0x7E12])
    cam = h20t_thermal_640()
    if tuple(size) != (cam.width, cam.height):
        cam = cam.scaled(*size)
    k = 0
    with open(out / "index.csv", "w", newline="") as f, rgb._progress(progress, "train-thermal: rendering", n_images) as bar:
        wr = csv.writer(f)
        wr.writerow(rgb.TRAIN_INDEX_COLUMNS + ("ambient_c", "palette"))
        scene = 0
        while k < n_images:
            plant = rgb._random_plant(rng, f"train-thermal-{scene}")
            kind = str(rng.choice(["grass", "gravel", "soil"]))
            sun_az, sun_el = float(rng.uniform(100, 260)), float(rng.uniform(25, 70))
            light = Lighting.from_sun_angles(sun_az, sun_el)
            sc_seed = int(rng.integers(0, 2**31))
            world = World(plant, Appearance(ground_kind=kind, ground_seed=sc_seed, texture_seed=sc_seed), light)
            cond = ThermalConditions(ambient_c=float(rng.uniform(5, 35)), wind_m_s=float(rng.uniform(0, 6)),
                                     dni_w_m2=float(rng.uniform(450, 950)),
                                     module_sigma_k=float(rng.uniform(0.1, 0.6)),
                                     frame_fraction=float(rng.uniform(0.3, 0.7)))
            tw = ThermalWorld.create(world, cond, seed=sc_seed, defects_per_kind=int(rng.integers(0, 3)))
            ren = ThermalRenderer(tw, cam, seed=sc_seed, netd_k=float(rng.uniform(0.03, 0.1)))
            for _ in range(views_per_scene):
                if k >= n_images:
                    break
                row = int(rng.choice(plant.row_ids()))
                dist = float(rng.uniform(8, 30))
                el = float(rng.uniform(30, 80))
                yo = float(rng.uniform(-40, 40))
                b = plant.benches(row)
                ax = plant.row_axis(row)
                start, end = b[0].left_end_m, b[-1].right_end_m
                look = start + ax * rng.uniform(-3, float(np.linalg.norm(end - start)) + 3)
                nrm = plant.row_normal(row)
                face = np.array([nrm[0], nrm[1], 0.0]) / np.linalg.norm(nrm[:2])
                side = 1.0 if rng.random() < 0.9 else -1.0
                e, y = math.radians(el), math.radians(yo)
                to_cam = math.cos(e) * (math.cos(y) * side * face + math.sin(y) * ax) + np.array([0, 0, math.sin(e)])
                pose = look_at(look + dist * to_cam, look + rng.normal(0, 1.0, 3))
                t_c, truth = ren.render_c_with_truth(pose, t_s=float(k), masks=True)
                palette = "ironbow" if rng.random() < 0.2 else "white_hot"
                if rng.random() < 0.5:
                    span = None  # AGC
                else:
                    lo, hi = display_span_c(tw)
                    span = (lo + rng.normal(0, 2), hi + rng.normal(0, 2))
                    if span[1] - span[0] < 4:
                        span = (span[0], span[0] + 4)
                img = thermal_view(t_c, span, palette)
                ok, enc = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(70, 96))])
                img = cv2.imdecode(enc, cv2.IMREAD_COLOR)
                nm = f"{k:06d}.png"
                cv2.imwrite(str(out / "images" / nm), img)
                cv2.imwrite(str(out / "masks" / nm), truth.instance_mask)
                cv2.imwrite(str(out / "rows" / nm), truth.row_mask)
                cv2.imwrite(str(out / "radiometric" / nm), dn_from_celsius(t_c))
                m0 = plant.modules[0]
                wr.writerow([f"images/{nm}", f"masks/{nm}", f"rows/{nm}", scene,
                             int(np.count_nonzero(np.unique(truth.instance_mask))), round(dist, 2), round(el, 1),
                             round(yo, 1), kind, round(sun_el, 1), "portrait" if m0.height_m > m0.width_m else "landscape",
                             int(plant.lines_of.max()) + 1, round(m0.tilt_deg, 1), round(cond.ambient_c, 1), palette])
                f.flush()
                k += 1
                bar(1)
            scene += 1
    return out
