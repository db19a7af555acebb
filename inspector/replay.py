"""Offline replay: a flight folder through the whole localization pipeline into a run folder.

    frames (+ --fps subsampling, --crop narrow band)
      -> detector (unet | yolo | edge | truth)
      -> association (structure, anchors, tracking, plant ids)      inspector.vision.association
      -> Localizer (EPnP + paper Kalman | bias EKF) with telemetry   inspector.estimation.localizer
      -> run folder: detections.jsonl, poses.csv (kalman + pnp rows), telemetry.csv, events.log,
         config.toml (resolved), run.json (flight path, options, summary)   inspector.runfolder

`ReplayPipeline` is the per-frame part (no files): it is what `replay_flight` drives and what a
test can call frame by frame. `replay_flight` adds the flight-folder reading and the run-folder
writing, and is used by `inspector replay` and by the evaluation matrix (`inspector.matrix`).

Two paper variants are options of the replay:

* `fps`: process the flight at a lower rate than it was recorded (the paper's PPA2 5 fps pass:
  the 15 fps stream limited to 5 fps). Frames are kept by time: the first frame, then the first
  frame at or after every further 1/fps seconds (a 15 fps flight at 5 fps keeps every third).
* `crop`: the paper's "PPA2 - narrow" variant of Table 2, "cropping the image by 20 % on each
  side" to keep the sun reflection near the image side out of the field of view. The image is
  cut to the central vertical band [crop*W, (1-crop)*W) x [0, H) before the detector; the whole
  pipeline then works with the cropped camera (same lens, principal point shifted), and the
  detections are written back in full-frame pixels. `run.json` records the band (`roi_px`) so
  `inspector eval` counts as possible only the modules and gaps fully inside it.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from inspector.camera import CameraModel
from inspector.errors import ConfigError, FlightFolderError, InspectorError

DETECTORS = ("unet", "yolo", "edge", "truth")
FILTERS = ("paper", "ekf")


# --------------------------------------------------------------------------- options
@dataclass(frozen=True, slots=True)
class ReplayOptions:
    """What to replay and how.

    detector : "unet", "yolo", "edge" or "truth" (truth/visible.csv quads, for testing the chain)
    fps : processing rate [1/s]; None = every frame of the flight
    crop : fraction of the image width cut away on each side (paper's narrow variant: 0.2) [-]
    filter : "paper" (the paper's diagonal-gain Kalman) or "ekf" (bias EKF)
    row : inspected row; None = flight.toml `inspected_row`
    max_frames : stop after this many processed frames (None = all)
    truth_noise_px, truth_drop_rate, truth_fp_per_frame, truth_seed : degradations of the truth
        detector (see inspector.vision.truth_detector.TruthDetectorParams)
    config : mission TOML whose [detector], [structure], [tracking] and [localization] sections
        are used (None = the defaults of inspector.config, i.e. the paper's parameters)
    weights_dir : folder with manifest.toml and the ONNX files (None = config / default weights/)
    threads : onnxruntime threads of the CNN detectors
    unet_width : U-Net input width [px] (a multiple of 16) or "auto" (from the module size seen
        from the GNSS track's typical position, `inspector.vision.unet.auto_unet_width`); None = the
        config's detector.unet_input_width
    """

    detector: str = "truth"
    fps: float | None = None
    crop: float = 0.0
    filter: str = "paper"
    row: int | None = None
    max_frames: int | None = None
    truth_noise_px: float = 0.0
    truth_drop_rate: float = 0.0
    truth_fp_per_frame: float = 0.0
    truth_seed: int = 0
    config: Path | None = None
    weights_dir: Path | None = None
    threads: int = 2
    unet_width: int | str | None = None

    def __post_init__(self) -> None:
        if self.detector not in DETECTORS:
            raise ConfigError(f"replay: --detector {self.detector!r} is not one of {', '.join(DETECTORS)}")
        if self.filter not in FILTERS:
            raise ConfigError(f"replay: --filter {self.filter!r} is not one of {', '.join(FILTERS)}")
        if self.fps is not None and not (self.fps > 0 and math.isfinite(self.fps)):
            raise ConfigError(f"replay: --fps {self.fps!r} must be a number > 0")
        if not (0.0 <= self.crop < 0.5):
            raise ConfigError(f"replay: --crop {self.crop!r} must be in [0, 0.5) (fraction cut on each side)")
        if self.max_frames is not None and self.max_frames < 1:
            raise ConfigError(f"replay: max_frames = {self.max_frames} must be >= 1")
        if self.threads < 1:
            raise ConfigError(f"replay: threads = {self.threads} must be >= 1")
        if self.unet_width is not None and self.unet_width != "auto":
            from inspector.vision.unet import unet_sizes

            try:
                unet_sizes(self.unet_width)
            except ConfigError as e:
                raise ConfigError(f"replay: --unet-width {self.unet_width!r}: {e}") from None


# --------------------------------------------------------------------------- pure helpers
def select_frames(t_s: np.ndarray, fps: float | None, flight_fps: float | None = None) -> np.ndarray:
    """Indices of the frames processed at `fps` (all when None or >= the flight's rate).

    The processing instants are t_0 + k / fps; each takes the frame nearest to it (once), so a
    15 fps stream at 5 fps keeps exactly every third frame even with jittered stamps, and a
    rate that does not divide the stream keeps frames 1/fps +- one frame period apart.

    Parameters
    ----------
    t_s : (N,) capture times of the flight's frames, non-decreasing [s]
    fps : wanted processing rate [1/s]
    flight_fps : the flight's own rate [1/s] (only used to refuse a higher fps)
    """
    t = np.asarray(t_s, float)
    if fps is None or t.size == 0:
        return np.arange(t.size)
    if flight_fps is not None and fps > flight_fps * 1.0001:
        raise ConfigError(f"replay: --fps {fps:g} is above the flight's {flight_fps:g} fps (cannot upsample)")
    if flight_fps is not None and fps >= flight_fps * 0.9999:
        return np.arange(t.size)
    half_frame = 0.5 * float(np.median(np.diff(t))) if t.size > 1 else 0.0
    targets = t[0] + np.arange(0.0, t[-1] - t[0] + half_frame + 1e-9, 1.0 / fps)
    j = np.clip(np.searchsorted(t, targets), 1, t.size - 1) if t.size > 1 else np.zeros(targets.size, int)
    if t.size > 1:
        j = np.where(np.abs(t[j - 1] - targets) <= np.abs(t[j] - targets), j - 1, j)
    _, first = np.unique(j, return_index=True)
    return j[np.sort(first)].astype(int)


def crop_roi(width: int, height: int, crop: float) -> tuple[int, int, int, int]:
    """(x0, y0, x1, y1) of the central vertical band keeping [crop*W, (1-crop)*W) x [0, H).

    x1 / y1 are exclusive (slicing bounds): a pixel u is inside when x0 <= u <= x1 - 1.
    """
    if not (0.0 <= crop < 0.5):
        raise ConfigError(f"crop = {crop!r} must be in [0, 0.5)")
    x0 = int(round(crop * width))
    return x0, 0, width - x0, height


def cropped_camera(cam: CameraModel, roi: tuple[int, int, int, int]) -> CameraModel:
    """The camera of the sub-image `roi` (same lens; principal point moved with the origin)."""
    x0, y0, x1, y1 = roi
    return CameraModel(x1 - x0, y1 - y0, cam.fx, cam.fy, cam.cx - x0, cam.cy - y0, cam.dist)


def flight_direction(plant, row: int, vel_enu_m_s: np.ndarray) -> int:
    """+1 when the flight goes towards increasing columns of `row` (its row axis), else -1.

    From the mean telemetry velocity projected on the row axis (`Plant.row_axis`); +1 when the
    vehicle does not move along the row.
    """
    v = np.asarray(vel_enu_m_s, float).reshape(-1, 3)
    v = v[np.isfinite(v).all(axis=1)]
    if v.size == 0:
        return 1
    along = float(v.mean(axis=0) @ plant.row_axis(row))
    return -1 if along < -0.05 else 1


def _none_if_nan(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


# --------------------------------------------------------------------------- pipeline
@dataclass(frozen=True, slots=True)
class FrameResult:
    """Everything the pipeline produced for one processed frame (pixels in full-frame coords).

    detections : the detector's Detections (corners in full-frame distorted px)
    module_ids, track_ids : per detection (None when not associated / filtered by structure)
    gaps : bench gaps of the inspected row, DESIGN.md detections.jsonl dicts (full-frame px)
    bench_end : a row end of the inspected row is in view and confirmed
    estimate : the Localizer's PoseEstimate
    assoc_status : the associator's status ("uninitialised", "initialised", "tracking", ...)
    timings_ms : association sub-stages (structure, anchors, tracking, association)
    """

    frame: int
    t_s: float
    detections: Any
    module_ids: list
    track_ids: list
    gaps: list
    bench_end: bool
    estimate: Any
    assoc_status: str
    timings_ms: dict = field(default_factory=dict)


class ReplayPipeline:
    """Detector -> association -> localizer for one flight, frame by frame (no files).

    Parameters
    ----------
    plant : the model the app is given (plant.geojson of the flight)
    cam : the flight's camera (full frame)
    row : inspected row
    direction : +1 / -1 flight direction along the row's columns
    detect : callable (frame, image) -> Detections, run on the (cropped) image
    options : ReplayOptions (filter, crop)
    sections : dict of the config sections "structure", "tracking", "localization"
    camera_mount : rotation from the gimbal camera's axes to `cam`'s (a thermal flight folder: its
        thermal.json rig), None = `cam` is the gimbal's camera
    """

    def __init__(self, plant, cam: CameraModel, row: int, direction: int, detect: Callable, options: ReplayOptions,
                 sections: dict, camera_mount: np.ndarray | None = None) -> None:
        from inspector.estimation.localizer import Localizer, LocalizerParams
        from inspector.vision.anchors import detector_anchor_params
        from inspector.vision.association import AssociationParams, Associator
        from inspector.vision.structure import StructureParams
        from inspector.vision.tracking import TrackerParams

        self.plant, self.full_cam, self.row, self.options = plant, cam, row, options
        self.roi = crop_roi(cam.width, cam.height, options.crop) if options.crop > 0 else None
        self.cam = cropped_camera(cam, self.roi) if self.roi else cam
        self.offset_px = np.array(self.roi[:2], float) if self.roi else np.zeros(2)
        self.detect = detect
        st, tr, lo = sections["structure"], sections["tracking"], sections["localization"]
        sp = StructureParams(border_margin_px=st.border_margin_px, max_overlap=st.max_overlap,
                             size_percentile=st.size_percentile, size_tol=st.size_divergence,
                             ransac_residual=st.ransac_residual_frac, parallel_tol_deg=st.parallel_tol_deg,
                             gap_th=st.gap_th)
        tp = TrackerParams(alpha=tr.alpha, max_missed=tr.max_missed_frames)
        # the anchors' parameters the mission uses for this detector (the bench-end histogram cue off
        # for the CNNs): a held-out replica's start was found 10 frames late with the default's cue
        self.associator = Associator(plant, self.cam, row, AssociationParams(direction=direction),
                                     structure_params=sp, anchor_params=detector_anchor_params(options.detector),
                                     tracker_params=tp)
        lp = dataclasses.replace(LocalizerParams.from_config(lo), filter=options.filter)
        self._last_assoc = None
        self.localizer = Localizer(plant, self.cam, lp, associator=self._associate, camera_mount=camera_mount)

    def _associate(self, frame, t_s, dets, image, pose):
        self._last_assoc = self.associator.update(frame, t_s, dets, image, pose)
        return self._last_assoc

    def process(self, frame: int, t_s: float, image: np.ndarray | None, telemetry) -> FrameResult:
        """Run one frame. `image` is the full frame (BGR uint8); `telemetry` the sample at t_s."""
        from inspector.estimation.localizer import TelemetrySample
        from inspector.types import Detections, ModuleDetection

        img = image
        if self.roi is not None and image is not None:
            x0, y0, x1, y1 = self.roi
            img = np.ascontiguousarray(image[y0:y1, x0:x1])
        dets = self.detect(frame, img)
        tel = None
        if telemetry is not None:
            tel = TelemetrySample(*(float(getattr(telemetry, f.name)) for f in dataclasses.fields(TelemetrySample)))
        self._last_assoc = None
        est = self.localizer.process(frame, t_s, dets, telemetry=tel, image=img)
        a = self._last_assoc
        by_obj: dict[int, tuple] = {}
        gaps: list[dict] = []
        bench_end = False
        status = "none"
        timings: dict = {}
        if a is not None:
            by_obj = {id(ad.detection): (ad.module_id, ad.track_id) for ad in a.detections}
            off = self.offset_px
            gaps = [{"u_px": round(float(g.u_px + off[0]), 2), "v_px": round(float(g.v_px + off[1]), 2),
                     "row": int(g.row), "bench_a": int(g.bench_a), "bench_b": int(g.bench_b)} for g in a.anchors.gaps]
            bench_end = bool(a.anchors.bench_end)
            status = a.status
            timings = dict(a.timings_ms)
        mids = [by_obj.get(id(d), (None, None))[0] for d in dets.modules]
        tids = [by_obj.get(id(d), (None, None))[1] for d in dets.modules]
        tids = [None if t is None or t < 0 else int(t) for t in tids]
        if self.roi is not None:
            off = self.offset_px
            mods = tuple(ModuleDetection(np.asarray(d.corners_px, float) + off, (d.center_px[0] + off[0],
                                         d.center_px[1] + off[1]), d.size_px, d.angle_rad, d.score,
                                         None if d.contour_px is None else np.asarray(d.contour_px) + off,
                                         d.logical_rc) for d in dets.modules)
            dets = Detections(mods, dets.timings_ms, dets.method)
        return FrameResult(frame, t_s, dets, mids, tids, gaps, bench_end, est, status, timings)


def thermal_camera_mount(flight_dir: Path) -> np.ndarray | None:
    """The thermal camera's rotation against the gimbal's wide camera from a thermal flight folder's
    thermal.json (`rig.q_rgb_from_thermal_wxyz`, written by `inspector dataset make *-thermal` and by
    thermal missions), None when the file or its rig is absent; a malformed rig names the file."""
    import json

    from inspector.thermal import ThermalRig

    p = Path(flight_dir) / "thermal.json"
    if not p.exists():
        return None
    try:
        d = json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise FlightFolderError(f"{p}: not valid JSON ({e})") from None
    if not isinstance(d, dict) or "rig" not in d:
        return None
    return np.asarray(ThermalRig.from_json_dict(d["rig"], f"{p} rig").r_rgb_from_thermal, float)


# --------------------------------------------------------------------------- detector factory
def _config_sections(config: Path | None) -> tuple[dict, str]:
    """The detector/structure/tracking/localization sections (config file or defaults) + TOML."""
    from inspector import config as C

    if config is not None:
        cfg = C.load_mission(config)
        secs = {"detector": cfg.detector, "structure": cfg.structure, "tracking": cfg.tracking,
                "localization": cfg.localization}
    else:
        secs = {"detector": C.DetectorSection(), "structure": C.StructureSection(), "tracking": C.TrackingSection(),
                "localization": C.LocalizationSection()}
    return secs, C.dumps_toml({k: C.to_dict(v) for k, v in secs.items()})


def weights_available(name: str, weights_dir: Path | None = None) -> tuple[bool, str]:
    """(True, sha256) when the manifest lists `name` and its file verifies, else (False, reason)."""
    from inspector.errors import WeightsError
    from inspector.weights import load_manifest

    try:
        entry = load_manifest(weights_dir).entry(name)
        entry.verify()
        return True, entry.sha256
    except WeightsError as e:
        return False, str(e)


def typical_view_position(plant, row: int, positions_m: np.ndarray) -> np.ndarray:
    """The camera position (plant frame) of median distance to the inspected row's nearest
    module among `positions_m` (N, 3): the flight's typical view of the row, not the approach
    from beyond its end that a first frame may be."""
    c = plant.centers_m[plant.row_modules(row)]
    p = np.asarray(positions_m, float).reshape(-1, 3)
    d = np.linalg.norm(p[:, None, :] - c[None, :, :], axis=2).min(axis=1)
    return p[int(np.argsort(d, kind="stable")[len(d) // 2])]


def row_view_short_px(flight, plant, row: int, cam: CameraModel,
                      in_span: np.ndarray | None = None) -> float | None:
    """Expected module short side [px] of `row` in the images of `cam`, seen from the GNSS
    track's `typical_view_position` (telemetry samples `in_span`, default all); None without GNSS."""
    from inspector.vision.unet import view_short_side_px

    tel = flight.telemetry
    if not len(tel):
        return None
    sel = np.ones(len(tel.t_s), bool) if in_span is None else np.asarray(in_span, bool)
    lla = np.stack([np.asarray(tel[c], float)[sel] for c in ("lon_deg", "lat_deg", "alt_m")])
    ok = np.isfinite(lla).all(axis=0)
    if not ok.any():
        return None
    pos = np.asarray(plant.frame.to_enu(*lla[:, ok]), float).reshape(-1, 3)
    return view_short_side_px(cam, typical_view_position(plant, row, pos), plant.corners_m[plant.row_modules(row)])


def unet_width_for(options: ReplayOptions, det_section, cam: CameraModel,
                   short_side_px: float | None) -> tuple[int, str]:
    """(U-Net input width, how it was chosen) from --unet-width, else detector.unet_input_width.

    `short_side_px`: the inspected row's module short side expected in the detector's images
    (`row_view_short_px`), needed for "auto"; `cam` is the camera of those images.
    """
    from inspector.vision.unet import MIN_SHORT_SIDE_NET_PX, auto_unet_width, net_scale

    want = options.unet_width if options.unet_width is not None else det_section.unet_input_width
    if want != "auto":
        return int(want), "fixed"
    if short_side_px is None:
        raise ConfigError("replay: U-Net width \"auto\" needs GNSS positions (telemetry.csv)")
    wh = (cam.width, cam.height)
    w = auto_unet_width(short_side_px, wh)
    return w, (f"auto: module short side {short_side_px:.1f} px -> {short_side_px * net_scale(w, wh):.1f} "
               f"net px at width {w} (minimum {MIN_SHORT_SIDE_NET_PX:g})")


def unet_model_for(camera: str) -> str:
    """Manifest entry of the U-Net for a flight's camera (flight.toml `camera`): "unet_thermal"
    (trained on 8-bit thermal views) for "thermal", else the RGB "unet"."""
    return "unet_thermal" if camera == "thermal" else "unet"


def thermal_unet_sizes(options: ReplayOptions, det_section, weights_dir: Path | None) -> dict:
    """UNetDetector sizes of the thermal U-Net: its manifest content aspect (5:4, the 640x512
    camera) at --unet-width / detector.unet_input_width; "auto" (calibrated on RGB module sizes)
    keeps the manifest's own width."""
    from inspector.vision.unet import manifest_unet_sizes

    want = options.unet_width if options.unet_width is not None else det_section.unet_input_width
    return manifest_unet_sizes(want, unet_model_for("thermal"), weights_dir)


def build_detector(options: ReplayOptions, flight_dir: Path, cam: CameraModel, det_section,
                   edge_kwargs: dict | None = None,
                   unet_short_px: float | None = None, camera: str = "rgb") -> tuple[Callable, dict]:
    """(detect(frame, image) -> Detections, weights sha256 by model) for the chosen method.

    `cam` is the camera of the images the detector gets (the cropped one with --crop).
    `edge_kwargs`: extra EdgeDetector arguments (module_size_m, preset) for the edge method.
    `unet_short_px`: expected module short side [px] in those images, for the "auto" U-Net width.
    `camera`: the flight's camera (flight.toml); "thermal" selects the thermal U-Net
    (:func:`unet_model_for`).
    For the U-Net the returned dict also holds "unet_input": "WxH (how it was chosen)".
    """
    from inspector.vision.detector import make_detector

    wdir = options.weights_dir or (Path(det_section.weights_dir) if det_section.weights_dir else None)
    shas: dict[str, str] = {}
    name = options.detector
    if name == "truth":
        from inspector.vision.truth_detector import TruthDetector, TruthDetectorParams

        roi = None
        if options.crop > 0:
            full = CameraModel.load(flight_dir / "camera.json")
            roi = crop_roi(full.width, full.height, options.crop)
        det = TruthDetector.from_flight(flight_dir, TruthDetectorParams(
            noise_px=options.truth_noise_px, drop_rate=options.truth_drop_rate,
            false_positives_per_frame=options.truth_fp_per_frame, seed=options.truth_seed), roi)
        return det.detect_frame, shas
    if name in ("unet", "yolo"):
        model = unet_model_for(camera) if name == "unet" else name
        ok, info = weights_available(model, wdir)
        if not ok:
            raise InspectorError(f"replay --detector {name}: {info}")
        shas[model] = info
        manifest = None if wdir is None else Path(wdir) / "manifest.toml"
        kw: dict[str, Any] = {}
        if name == "unet" and model == "unet":
            from inspector.vision.unet import unet_sizes

            width, how = unet_width_for(options, det_section, cam, unet_short_px)
            kw = unet_sizes(width)
            shas["unet_input"] = f"{kw['input_size'][0]}x{kw['input_size'][1]} ({how})"
        elif name == "unet":
            kw = thermal_unet_sizes(options, det_section, wdir)
            shas["unet_input"] = f"{kw['input_size'][0]}x{kw['input_size'][1]} ({model})"
        det = make_detector(name, manifest=manifest, threads=options.threads, **kw,
                            **({"model": model} if name == "unet" else {}))
        return (lambda frame, image: det.detect(image)), shas
    # edge
    mask_fn = None
    if det_section.preseg:
        ok, info = weights_available("preseg", wdir)
        if not ok:
            raise InspectorError(f"replay --detector edge with detector.preseg: {info}")
        from inspector.vision.unet import PreSegmenter

        shas["preseg"] = info
        pre = PreSegmenter(manifest=None if wdir is None else Path(wdir) / "manifest.toml", threads=options.threads)
        mask_fn = pre.mask
    det = make_detector("edge", camera=cam, mask_fn=mask_fn, max_dim_px=det_section.edge_max_dim_px,
                        **(edge_kwargs or {}))
    return (lambda frame, image: det.detect(image)), shas


# --------------------------------------------------------------------------- the run
@dataclass(frozen=True, slots=True)
class ReplaySummary:
    """What a replay did (also stored in run.json under "summary")."""

    run_dir: Path
    flight_dir: Path
    detector: str
    frames_total: int
    frames_processed: int
    pnp_frames: int
    locked_frames: int
    wall_s: float
    pipeline_ms_median: float

    def to_json(self) -> dict:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["run_dir"], d["flight_dir"] = str(self.run_dir), str(self.flight_dir)
        return d


class _Progress:
    """A rich progress bar, or nothing."""

    def __init__(self, on: bool, text: str, total: int) -> None:
        self.on, self.text, self.total = on, text, total
        self._p = None

    def __enter__(self):
        if self.on:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self._p = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                               TextColumn("{task.fields[info]}"), TimeRemainingColumn(), transient=False)
            self._p.start()
            self._task = self._p.add_task(self.text, total=self.total, info="")
        return self

    def advance(self, info: str = "") -> None:
        if self._p is not None:
            self._p.update(self._task, advance=1, info=info)

    def __exit__(self, *exc) -> None:
        if self._p is not None:
            self._p.stop()


def replay_flight(flight_dir: str | Path, out_dir: str | Path, options: ReplayOptions = ReplayOptions(),
                  progress: bool = False) -> ReplaySummary:
    """Replay a flight folder into the run folder `out_dir` (created; files written as they come).

    Raises
    ------
    FlightFolderError : unreadable flight folder
    ConfigError / InspectorError : bad options, missing weights, no inspected row
    """
    from inspector.plant import load_plant
    from inspector.record import read_flight
    from inspector.runfolder import RunWriter

    flight_dir = Path(flight_dir).resolve()
    flight = read_flight(flight_dir, truth=False)
    plant = load_plant(flight.plant_path)
    row = options.row if options.row is not None else flight.inspected_row
    if row is None:
        raise FlightFolderError(f"{flight_dir / 'flight.toml'}: no inspected_row; pass --row")
    if row not in plant.row_ids():
        raise FlightFolderError(f"{flight_dir}: inspected row {row} is not in {flight.plant_path} "
                                f"(rows {plant.row_ids()})")
    cam = flight.camera
    sel = select_frames(flight.frames.t_s, options.fps, flight.fps)
    if options.max_frames is not None:
        sel = sel[:options.max_frames]
    if sel.size == 0:
        raise FlightFolderError(f"{flight_dir / 'frames.csv'}: no frames to replay")
    t_span = flight.frames.t_s[sel]
    tel_t = flight.telemetry.t_s
    in_span = (tel_t >= t_span[0] - 1.0) & (tel_t <= t_span[-1] + 1.0)
    from inspector.geo import ned_to_enu

    vel = ned_to_enu(np.stack([flight.telemetry[c][in_span] for c in ("vn_m_s", "ve_m_s", "vd_m_s")], axis=1))
    direction = flight_direction(plant, row, vel)
    secs, cfg_toml = _config_sections(options.config)
    pipe_cam = cropped_camera(cam, crop_roi(cam.width, cam.height, options.crop)) if options.crop > 0 else cam
    m0 = plant.modules[int(plant.row_modules(row)[0])]  # the edge method's aspect/corner model
    camera = "thermal" if flight.meta.get("camera") == "thermal" else "rgb"
    edge_kwargs = {"module_size_m": (float(m0.width_m), float(m0.height_m)), "preset": camera}
    unet_short_px = (row_view_short_px(flight, plant, row, pipe_cam, in_span)
                     if options.detector == "unet" and camera == "rgb" else None)
    detect, shas = build_detector(options, flight_dir, pipe_cam, secs["detector"], edge_kwargs, unet_short_px,
                                  camera)
    unet_input = shas.pop("unet_input", None)
    pipe = ReplayPipeline(plant, cam, row, direction, detect, options, secs,
                          thermal_camera_mount(flight_dir) if camera == "thermal" else None)

    out = Path(out_dir)
    meta = {"flight": str(flight_dir), "flight_name": flight.name, "detector": options.detector,
            "fps": options.fps, "flight_fps": flight.fps, "crop": options.crop,
            "roi_px": list(pipe.roi) if pipe.roi else None, "filter": options.filter, "inspected_row": int(row),
            "unet_input": unet_input,
            "direction": int(direction), "frames_selected": int(sel.size),
            "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in dataclasses.asdict(options).items()}}
    t_start = time.perf_counter()
    n_pnp = n_lock = 0
    totals: list[float] = []
    with RunWriter(out) as w:
        w.write_meta(cfg_toml, shas, meta)
        w.event(float(t_span[0]), f"replay {flight_dir} detector={options.detector} filter={options.filter} "
                                  f"fps={options.fps} crop={options.crop} row={row} direction={direction:+d} "
                                  f"frames={sel.size}/{len(flight.frames)}"
                                  + (f" unet_input={unet_input}" if unet_input else ""))
        last_status = None
        end_in_view = False
        with _Progress(progress, f"replay {flight.name} [{options.detector}]", int(sel.size)) as bar:
            for i in sel:
                i = int(i)
                frame = int(flight.frames.frame[i])
                t_s = float(flight.frames.t_s[i])
                image = flight.load_frame(i)
                tel = flight.telemetry_at(t_s) if len(flight.telemetry) else None
                r = pipe.process(frame, t_s, image, tel)
                est = r.estimate
                if tel is not None:
                    w.telemetry(t_s, tel.lat_deg, tel.lon_deg, tel.alt_m, (tel.vn_m_s, tel.ve_m_s, tel.vd_m_s),
                                (tel.roll_deg, tel.pitch_deg, tel.yaw_deg),
                                (tel.gimbal_roll_deg, tel.gimbal_pitch_deg, tel.gimbal_yaw_deg))
                tim = {k: round(float(v), 3) for k, v in est.timings_ms.items() if not k.startswith("det_")}
                tim.update({k: round(float(v), 3) for k, v in r.timings_ms.items()})
                loc = {"status": est.status, "reason": est.reason, "assoc_status": r.assoc_status,
                       "eps_r_px": _none_if_nan(est.eps_r_px), "eps_d_m": _none_if_nan(est.eps_d_m),
                       "th_r_px": _none_if_nan(est.th_r_px), "w_pnp": _none_if_nan(est.w_pnp),
                       "n_points": int(est.n_points), "timings_ms": tim}
                gnss = [_none_if_nan(v) for v in np.asarray(est.gnss_position_m, float)]
                w.detections(frame, t_s, r.detections, r.module_ids, r.track_ids, r.gaps, r.bench_end,
                             extra={"localization": loc, "gnss_m": gnss})
                w.pose(frame, t_s, est.pose, "kalman", est.eps_r_px, est.n_points)
                w.pose(frame, t_s, est.pose_pnp, "pnp", est.eps_r_px, est.n_points)
                n_pnp += est.pose_pnp is not None
                n_lock += est.status in ("pnp", "rejected", "predicted")
                totals.append(float(est.timings_ms.get("total", math.nan)))
                if r.assoc_status != last_status and r.assoc_status in ("initialised", "repaired", "lost"):
                    w.event(t_s, f"frame {frame}: association {r.assoc_status}")
                if r.bench_end and not end_in_view:
                    w.event(t_s, f"frame {frame}: bench end in view")
                end_in_view = r.bench_end
                last_status = r.assoc_status
                bar.advance(f"{est.status:9s} eps_r={est.eps_r_px:5.2f}px" if math.isfinite(est.eps_r_px)
                            else f"{est.status:9s}")
        wall = time.perf_counter() - t_start
        summary = ReplaySummary(out, flight_dir, options.detector, len(flight.frames), int(sel.size), n_pnp, n_lock,
                                round(wall, 3), float(np.nanmedian(totals)) if totals else math.nan)
        w.event(float(t_span[-1]), f"done: {sel.size} frames in {wall:.1f} s, PnP in {n_pnp}, "
                                   f"visual lock in {n_lock}, repairs {pipe.associator.n_repairs}")
        meta["summary"] = summary.to_json()
        meta["association_repairs"] = int(pipe.associator.n_repairs)
        w.write_meta(cfg_toml, shas, meta)
    return summary


__all__ = ["ReplayOptions", "ReplayPipeline", "ReplaySummary", "FrameResult", "replay_flight", "select_frames",
           "crop_roi", "cropped_camera", "flight_direction", "build_detector",
           "unet_width_for", "unet_model_for", "thermal_unet_sizes", "typical_view_position", "row_view_short_px",
           "weights_available", "DETECTORS",
           "FILTERS"]
