"""Mission configuration: a strict TOML -> frozen dataclass loader and the mission schema.

The loader is generic (`load_dataclass`): any frozen dataclass whose fields carry
``metadata={"doc": ..., "min": ..., "max": ...}`` can be filled from a TOML table. It is strict:

- unknown keys are rejected with their dotted path (and the nearest known key as a hint);
- wrong types are rejected (an int is accepted for a float, a bool is never a number);
- ranges come from field metadata: ``min``/``max`` (inclusive), ``gt``/``lt`` (exclusive);
  for tuples they apply to every element;
- nested dataclasses are TOML sub-tables (``[sim.model_offset]``);
- every message reads ``FILE: dotted.key = VALUE: reason``.

`MissionConfig` composes the sections of a mission file with the paper's and DESIGN.md's
defaults; `load_mission(path)` reads one (``mission.plant`` is resolved relative to the TOML
file). `markdown_reference()` renders the key reference that docs/config.md holds.

Other stages define their own parameter dataclasses; the field names here follow DESIGN.md
so that wiring is ``UNetParams(threshold=cfg.detector.unet_threshold, ...)``.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from datetime import date, datetime, time, timezone
from pathlib import Path
from typing import Any, Iterator, Literal, Mapping, TypeVar

from inspector.errors import ConfigError

T = TypeVar("T")

_MISSING = dataclasses.MISSING


def opt(default: Any = _MISSING, doc: str = "", *, min: float | None = None, max: float | None = None,
        gt: float | None = None, lt: float | None = None, factory: Any = None) -> Any:
    """A dataclass field with its documentation and range in the metadata.

    Parameters
    ----------
    default : default value (omit for a required key)
    doc : one-line description with the unit, shown in docs/config.md
    min, max : inclusive bounds (numbers, or every element of a tuple)
    gt, lt : exclusive bounds
    factory : default factory (for nested sections)
    """
    meta = {"doc": doc}
    for k, v in (("min", min), ("max", max), ("gt", gt), ("lt", lt)):
        if v is not None:
            meta[k] = v
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    if default is _MISSING:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------- generic loader


class _Bad(Exception):
    """Internal: a value failed its type/range check; `key` is the dotted key of the culprit."""

    def __init__(self, key: str, value: Any, reason: str) -> None:
        super().__init__(reason)
        self.key, self.value, self.reason = key, value, reason


def format_value(value: Any) -> str:
    """A value the way it would be written in TOML (for error messages)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, Path):
        return format_value(str(value))
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(format_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {format_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (datetime, date, time)):
        return value.isoformat()
    return repr(value)


def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is bool:
        return "a boolean"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if tp is Path:
        return "a path string"
    if tp is datetime:
        return "an ISO 8601 date-time with UTC offset"
    if origin is Literal:
        return "one of " + ", ".join(format_value(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            inner = _type_name(args[0])
            if typing.get_origin(args[0]) is tuple:
                return f"a list of lists of {len(typing.get_args(args[0]))} values"
            return f"a list of {inner.removeprefix('an ').removeprefix('a ')}s"
        return f"a list of {len(args)} values"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp) if a is not type(None))
    if dataclasses.is_dataclass(tp):
        return "a table"
    return str(tp)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_range(key: str, value: Any, meta: Mapping[str, Any]) -> None:
    if not _is_number(value):
        return
    if "min" in meta and value < meta["min"]:
        raise _Bad(key, value, f"must be >= {meta['min']:g}")
    if "max" in meta and value > meta["max"]:
        raise _Bad(key, value, f"must be <= {meta['max']:g}")
    if "gt" in meta and not value > meta["gt"]:
        raise _Bad(key, value, f"must be > {meta['gt']:g}")
    if "lt" in meta and not value < meta["lt"]:
        raise _Bad(key, value, f"must be < {meta['lt']:g}")


def _convert(tp: Any, value: Any, key: str, meta: Mapping[str, Any]) -> Any:
    """Check `value` (as parsed by tomllib) against the annotation `tp`; return the typed value."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        errors = []
        for a in options:
            try:
                return _convert(a, value, key, meta)
            except _Bad as e:
                errors.append(e)
        if len(errors) == 1:
            raise errors[0]
        raise _Bad(key, value, f"must be {_type_name(tp)}")
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices or type(value) is not type(choices[0]):
            raise _Bad(key, value, f"must be {_type_name(tp)}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list):
            raise _Bad(key, value, f"must be {_type_name(tp)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]", meta) for i, v in enumerate(value))
        if len(value) != len(args):
            raise _Bad(key, value, f"must be a list of {len(args)} values (got {len(value)})")
        return tuple(_convert(a, v, f"{key}[{i}]", meta) for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise _Bad(key, value, "must be a table")
        return _build(tp, value, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise _Bad(key, value, "must be a boolean (true or false)")
        return value
    if tp is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise _Bad(key, value, "must be an integer")
        _check_range(key, value, meta)
        return value
    if tp is float:
        if not _is_number(value):
            raise _Bad(key, value, "must be a number")
        if not math.isfinite(value):
            raise _Bad(key, value, "must be finite")
        _check_range(key, value, meta)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise _Bad(key, value, "must be a string")
        return value
    if tp is Path:
        if not isinstance(value, str) or not value:
            raise _Bad(key, value, "must be a non-empty path string")
        return Path(value)
    if tp is datetime:
        parsed = value
        if isinstance(value, str):
            try:
                parsed = datetime.fromisoformat(value)
            except ValueError:
                raise _Bad(key, value, "is not an ISO 8601 date-time (e.g. 2026-06-21T10:00:00+02:00)") from None
        if not isinstance(parsed, datetime):
            raise _Bad(key, value, "must be an ISO 8601 date-time with UTC offset")
        if parsed.tzinfo is None:
            raise _Bad(key, value, "needs a UTC offset (e.g. +02:00 or Z)")
        return parsed
    raise TypeError(f"config field {key}: unsupported annotation {tp!r}")  # programming error


def _build(cls: type[T], data: Mapping[str, Any], prefix: str) -> T:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    dot = f"{prefix}." if prefix else ""
    for k in data:
        if k not in fields:
            near = difflib.get_close_matches(k, list(fields), n=1)
            hint = f" (did you mean {dot}{near[0]}?)" if near else f" (known: {', '.join(fields)})"
            raise _Bad(f"{dot}{k}", data[k], "unknown key" + hint)
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], f"{dot}{name}", f.metadata)
        elif f.default is _MISSING and f.default_factory is _MISSING:
            raise _Bad(f"{dot}{name}", None, "is missing")
    obj = cls(**kwargs)
    problems = getattr(obj, "problems", None)
    if problems is not None:
        for key, reason in problems():
            raise _Bad(f"{dot}{key}", _get_dotted(obj, key), reason)
    return obj


def _get_dotted(obj: Any, key: str) -> Any:
    for part in key.split("."):
        obj = getattr(obj, part.split("[")[0])
    return obj


def _message(source: str, e: _Bad) -> str:
    if e.reason == "is missing":
        return f"{source}: {e.key} is missing"
    return f"{source}: {e.key} = {format_value(e.value)}: {e.reason}"


def load_dataclass(cls: type[T], data: Mapping[str, Any], source: str = "config", prefix: str = "") -> T:
    """Build the frozen dataclass `cls` from a parsed TOML table, strictly.

    Parameters
    ----------
    cls : the dataclass type; field annotations drive the checks, field metadata the ranges
    data : the parsed table (e.g. from `tomllib.load`)
    source : file name used in error messages
    prefix : dotted path of `data` inside the file (for messages), "" for the top level

    Raises
    ------
    ConfigError : "FILE: dotted.key = VALUE: reason"
    """
    try:
        return _build(cls, data, prefix)
    except _Bad as e:
        raise ConfigError(_message(source, e)) from None


def read_toml(path: str | Path) -> dict[str, Any]:
    """Parse a TOML file; every failure is a ConfigError naming the file (and line)."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a directory, expected a TOML file") from None
    except OSError as e:
        raise ConfigError(f"{p}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{p}: not valid TOML ({e})") from None


# --------------------------------------------------------------------------- dumping


def to_dict(obj: Any) -> dict[str, Any]:
    """A config dataclass as TOML-ready nested dicts (paths as strings, tuples as lists)."""

    def conv(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: conv(getattr(v, f.name)) for f in dataclasses.fields(v) if f.init}
        if isinstance(v, tuple):
            return [conv(x) for x in v]
        if isinstance(v, Path):
            return str(v)
        return v

    return conv(obj)


def dumps_toml(data: Mapping[str, Any]) -> str:
    """Write nested dicts of TOML scalars/lists as TOML text (tables after the plain keys)."""
    out: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, datetime):
            return v.isoformat()
        if isinstance(v, float):
            return repr(v)
        if isinstance(v, list):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        return format_value(v)

    def table(d: Mapping[str, Any], name: str) -> None:
        plain = {k: v for k, v in d.items() if not isinstance(v, dict)}
        subs = {k: v for k, v in d.items() if isinstance(v, dict)}
        if name and (plain or not subs):
            out.append(f"\n[{name}]")
        for k, v in plain.items():
            out.append(f"{k} = {scalar(v)}")
        for k, v in subs.items():
            table(v, f"{name}.{k}" if name else k)

    table(data, "")
    return "\n".join(out).lstrip("\n") + "\n"


# --------------------------------------------------------------------------- the mission schema

DEFAULT_TIME = datetime.fromisoformat("2026-06-21T10:00:00+02:00")  # a sunny mid-morning, CEST


@dataclass(frozen=True, slots=True)
class MissionSection:
    """[mission]: what to inspect, where and when."""

    plant: Path = opt(doc="plant GeoJSON (DESIGN.md format), relative to this TOML file")
    name: str = opt("", "mission name used in run folder names; empty = the TOML file stem")
    time: datetime = opt(DEFAULT_TIME, "planned take-off time, ISO 8601 with UTC offset "
                                       "(a TOML offset date-time or a string)")
    rows: tuple[int, ...] = opt((), "ids of the rows to inspect, in any order; empty = every row", min=0)
    coverage_threshold: float = opt(0.99, "fraction of the inspected modules that need a valid patch "
                                          "for the mission to succeed", min=0.0, max=1.0)
    camera: Literal["rgb", "thermal", "both"] = opt("rgb", "which camera the inspection uses "
                                                           "(both: localize on RGB, patches from thermal; "
                                                           "thermal: detect, localize and patch on the "
                                                           "thermal frames alone)")

    def problems(self) -> Iterator[tuple[str, str]]:
        if len(set(self.rows)) != len(self.rows):
            yield "rows", "lists a row twice"


@dataclass(frozen=True, slots=True)
class CameraSection:
    """[camera]: the inspection (RGB) camera and frame rates."""

    model: Literal["h20t_wide", "explicit"] = opt(
        "h20t_wide", "h20t_wide = DJI Zenmuse H20T wide camera (1920x1080, see inspector/camera.py); "
                     "explicit = the intrinsics below")
    width: int = opt(0, "image width [px]; with h20t_wide, 0 = native 1920 (otherwise the lens is rescaled)", min=0)
    height: int = opt(0, "image height [px]; with h20t_wide, 0 = native 1080", min=0)
    fx: float = opt(0.0, "focal length x [px] (explicit only)", min=0.0)
    fy: float = opt(0.0, "focal length y [px] (explicit only)", min=0.0)
    cx: float = opt(-1.0, "principal point x [px] (explicit only); -1 = image centre", min=-1.0)
    cy: float = opt(-1.0, "principal point y [px] (explicit only); -1 = image centre", min=-1.0)
    dist: tuple[float, float, float, float, float] = opt((0.0, 0.0, 0.0, 0.0, 0.0),
                                                         "OpenCV distortion [k1, k2, p1, p2, k3] (explicit only)")
    fps: float = opt(30.0, "camera capture rate [1/s]", gt=0.0, max=240.0)
    processing_fps: float = opt(5.0, "rate at which frames are processed by the localizer [1/s]; the vehicle "
                                     "moves at most planner.max_move_per_frame_m between processed frames",
                                gt=0.0, max=240.0)

    def problems(self) -> Iterator[tuple[str, str]]:
        if self.processing_fps > self.fps:
            yield "processing_fps", f"exceeds camera.fps = {self.fps:g}"
        if (self.width == 0) != (self.height == 0):
            yield "width", "width and height must be given together"
        if self.model == "explicit":
            for k in ("width", "height", "fx", "fy"):
                if getattr(self, k) <= 0:
                    yield k, "must be > 0 with model = \"explicit\""
            if self.cx >= self.width or self.cy >= self.height:
                yield "cx", "principal point outside the image"
        else:
            for k in ("fx", "fy"):
                if getattr(self, k) != 0.0:
                    yield k, "only with model = \"explicit\""

    def camera_model(self):
        """The `inspector.camera.CameraModel` this section describes."""
        from inspector.camera import CameraModel, h20t_wide_1080p

        if self.model == "h20t_wide":
            cam = h20t_wide_1080p()
            return cam if self.width == 0 else cam.scaled(self.width, self.height)
        cx = (self.width - 1) / 2.0 if self.cx < 0 else self.cx
        cy = (self.height - 1) / 2.0 if self.cy < 0 else self.cy
        return CameraModel(self.width, self.height, self.fx, self.fy, cx, cy, self.dist)


@dataclass(frozen=True, slots=True)
class DetectorSection:
    """[detector]: PV module detection (paper section "CNN-Based PV Module Detection Methods")."""

    method: Literal["unet", "yolo", "edge"] = opt("unet", "detector used in flight and by default in replay")
    unet_input_width: int | Literal["auto"] = opt(
        480, "U-Net input width [px]: a multiple of 16 in [160, 1920] (16:9 content, height padded to "
             "a multiple of 16; 480 = the training size), or \"auto\" = the smallest of 480, 640, 800, 960 "
             "at which 90 % of the inspected row's modules in view are expected >= 12 net px on their "
             "short side (weights/MODEL_CARD.md \"Input size\"), seen from the middle of each planned "
             "pass (sim/fly: the widest row's choice) or from the GNSS track (replay; also "
             "`python -m inspector.train.evaluate`)")
    unet_threshold: float = opt(0.8, "U-Net mask threshold [-]", min=0.0, max=1.0)
    yolo_input: int = opt(640, "YOLOv8n-seg letterbox size [px] (a multiple of 32)", min=32)
    yolo_score: float = opt(0.8, "YOLO score threshold [-]", min=0.0, max=1.0)
    edge_max_dim_px: int = opt(800, "edge method: longest image side after scaling [px]", min=64)
    preseg: bool = opt(False, "edge method: use the U-Net row-area pre-segmentation")
    preseg_input: tuple[int, int] = opt((400, 225), "pre-segmentation U-Net input (width, height) [px]", min=16)
    weights_dir: str = opt("", "folder with the ONNX files and manifest.toml, relative to this TOML file; empty = $INSPECTOR_WEIGHTS or the repository's weights/")

    def problems(self) -> Iterator[tuple[str, str]]:
        if self.yolo_input % 32:
            yield "yolo_input", "must be a multiple of 32"
        w = self.unet_input_width
        if w != "auto" and (w % 16 or not 160 <= w <= 1920):
            yield "unet_input_width", "must be a multiple of 16 in [160, 1920] or \"auto\""


@dataclass(frozen=True, slots=True)
class StructureSection:
    """[structure]: semantic structure inference (paper section "Inference of semantic structure")."""

    border_margin_px: float = opt(1.0, "drop detections within this distance of the image border [px]", min=0.0)
    max_overlap: float = opt(0.2, "drop detections overlapping another by more than this fraction [-]",
                             min=0.0, max=1.0)
    size_percentile: float = opt(75.0, "percentile of the detection sizes giving the representative box [%]",
                                 min=0.0, max=100.0)
    size_divergence: float = opt(0.4, "accepted relative deviation of a box from the representative size [-]",
                                 gt=0.0, max=1.0)
    ransac_residual_frac: float = opt(0.2, "RANSAC line residual as a fraction of the representative height [-]",
                                      gt=0.0, max=1.0)
    parallel_tol_deg: float = opt(5.0, "lines of one bench must be parallel within this angle [deg]",
                                  gt=0.0, max=45.0)
    gap_th: float = opt(0.1, "bench-gap rule (1+th)*d_med < d < 2*(1-th)*d_med [-]", min=0.0, lt=0.5)


@dataclass(frozen=True, slots=True)
class TrackingSection:
    """[tracking]: module tracking (paper section "Module Tracking")."""

    alpha: float = opt(0.8, "associate a track with a detection when d < alpha*min(w,h)/2 [-]", gt=0.0, max=2.0)
    max_missed_frames: int = opt(5, "a track survives this many frames without a detection", min=0)


@dataclass(frozen=True, slots=True)
class LocalizationSection:
    """[localization]: EPnP + Kalman filter (paper section "UAV Localization via Semantic Structures")."""

    filter: Literal["paper", "ekf"] = opt("paper", "paper = the paper's diagonal-gain filter; "
                                                   "ekf = covariance filter with GNSS bias state")
    sigma: float = opt(0.16, "PnP weight sensitivity factor sigma [-]", gt=0.0, max=1.0)
    th_d_m: float = opt(10.0, "discard PnP positions farther than this from the prediction [m]", gt=0.0)
    th_r_factor: float = opt(2.0, "reprojection threshold th_r = factor * median(eps_r) [-]", gt=0.0)
    pnp_refine: bool = opt(False, "refine EPnP with Levenberg-Marquardt")
    rect_centre_correction: bool = opt(True, "U-Net/YOLO: move each module's rectangle centre to where the module "
                                             "centre projects (perspective), then solve PnP again")
    tilt_prior_deg: float = opt(0.2, "standard deviation of the telemetry camera tilt (gimbal/IMU roll, pitch), "
                                     "a prior on the PnP rotation; 0 = off [deg]", min=0.0, max=10.0)


@dataclass(frozen=True, slots=True)
class PlannerSection:
    """[planner]: sun-, reflection- and shadow-aware row planning."""

    standoff_m: float = opt(0.0, "distance camera - module centre [m]; 0 = choose from gsd_target_mm_px "
                                 "within [standoff_min_m, standoff_max_m]", min=0.0)
    standoff_min_m: float = opt(10.0, "minimum distance to the modules [m]", gt=0.0)
    standoff_max_m: float = opt(30.0, "maximum distance to the modules [m]", gt=0.0)
    gsd_target_mm_px: float = opt(10.0, "ground sample distance wanted on the modules [mm/px]", gt=0.0)
    max_view_angle_deg: float = opt(30.0, "maximum angle between module normal and line of sight [deg]",
                                    gt=0.0, lt=90.0)
    glare_margin_deg: float = opt(10.0, "minimum angle between line of sight and the specular direction [deg]",
                                  min=0.0, lt=90.0)
    shadow_margin_deg: float = opt(10.0, "minimum angle between line of sight and the sun direction, "
                                        "keeps the vehicle's shadow off the row [deg]", min=0.0, lt=90.0)
    min_sun_elevation_deg: float = opt(10.0, "refuse to plan with the sun lower than this [deg]",
                                       min=-90.0, max=90.0)
    min_irradiance_w_m2: float = opt(0.0, "minimum clear-sky irradiance in the module plane [W/m^2]; "
                                          "0 = off (600 is usual for thermography)", min=0.0, max=1500.0)
    min_height_m: float = opt(5.0, "minimum camera height above the modules' terrain [m]", min=0.0)
    max_height_m: float = opt(120.0, "maximum height above take-off [m]", gt=0.0)
    max_speed_m_s: float = opt(1.5, "maximum speed along a row [m/s]", gt=0.0, max=20.0)
    transit_speed_m_s: float = opt(5.0, "speed between rows and to the anchors [m/s]", gt=0.0, max=20.0)
    max_move_per_frame_m: float = opt(0.33, "maximum motion between processed frames [m] (paper: 1/3 module)",
                                      gt=0.0)
    geofence_polygon: tuple[tuple[float, float], ...] = opt(
        (), "geofence as [[lon_deg, lat_deg], ...] (>= 3 vertices); empty = none")
    geofence_radius_m: float = opt(0.0, "geofence radius around the plant centre [m]; 0 = none", min=0.0)

    def problems(self) -> Iterator[tuple[str, str]]:
        if self.standoff_min_m > self.standoff_max_m:
            yield "standoff_min_m", f"exceeds standoff_max_m = {self.standoff_max_m:g}"
        if self.standoff_m and not (self.standoff_min_m <= self.standoff_m <= self.standoff_max_m):
            yield "standoff_m", f"outside [standoff_min_m, standoff_max_m] = [{self.standoff_min_m:g}, " \
                                f"{self.standoff_max_m:g}]"
        if self.min_height_m >= self.max_height_m:
            yield "min_height_m", f"must be below max_height_m = {self.max_height_m:g}"
        if self.geofence_polygon and len(self.geofence_polygon) < 3:
            yield "geofence_polygon", "needs at least 3 vertices"
        for i, (lon, lat) in enumerate(self.geofence_polygon):
            if not (-180.0 <= lon <= 180.0 and -90.0 <= lat <= 90.0):
                yield f"geofence_polygon[{i}]", "lon/lat out of range"


@dataclass(frozen=True, slots=True)
class ThermalSection:
    """[thermal]: thermography conditions and the thermal camera (mission.camera = "thermal" or "both")."""

    min_irradiance_w_m2: float = opt(600.0, "thermal missions: minimum clear-sky irradiance in the module plane "
                                            "[W/m^2] (the planner uses the larger of this and planner's)",
                                     min=0.0, max=1500.0)
    max_view_angle_deg: float = opt(40.0, "thermal missions: maximum view angle [deg] (emissivity falls off "
                                          "beyond 60); the planner uses the smaller of this and planner's",
                                    gt=0.0, lt=90.0)
    max_gsd_mm_px: float = opt(30.0, "thermal missions: coarsest thermal ground sample distance [mm/px]; "
                                     "caps the standoff at max_gsd_mm_px * fx_thermal", gt=0.0, max=200.0)
    palette: Literal["white_hot", "ironbow"] = opt("white_hot", "8-bit view of the thermal frames for the detectors")


@dataclass(frozen=True, slots=True)
class GuidanceSection:
    """[guidance]: closed-loop setpoint generation."""

    setpoint_rate_hz: float = opt(20.0, "offboard setpoint rate [Hz] (PX4 needs > 2 Hz)", min=2.0, max=100.0)
    max_accel_m_s2: float = opt(2.0, "acceleration limit of the setpoints [m/s^2]", gt=0.0, max=10.0)
    max_yaw_rate_deg_s: float = opt(30.0, "yaw rate limit [deg/s]", gt=0.0, max=360.0)
    max_gimbal_rate_deg_s: float = opt(30.0, "gimbal pitch rate limit [deg/s]", gt=0.0, max=360.0)


@dataclass(frozen=True, slots=True)
class SafetySection:
    """[safety]: failsafes of the application (on top of PX4's own)."""

    pose_timeout_s: float = opt(1.5, "vision pose older than this counts as lost [s]", gt=0.0)
    camera_timeout_s: float = opt(1.5, "no camera frame for this long counts as a camera stall [s]", gt=0.0)
    telemetry_timeout_s: float = opt(2.0, "no telemetry for this long counts as a telemetry stall [s]", gt=0.0)
    vision_loss_action: Literal["hold_then_gnss", "rtl"] = opt(
        "hold_then_gnss", "on vision loss: hold and reacquire, then continue on GNSS; or return to launch")
    vision_loss_hold_s: float = opt(4.0, "how long to hold and reacquire before the vision-loss action [s]", min=0.0)
    battery_rtl_pct: float = opt(20.0, "return to launch below this battery level [%]", min=0.0, max=100.0)
    battery_land_pct: float = opt(8.0, "land where it is below this battery level [%]", min=0.0, max=100.0)
    link_loss_s: float = opt(3.0, "MAVLink silence that counts as link loss [s]", gt=0.0)
    loop_stall_s: float = opt(0.5, "an application loop silent this long triggers hold [s]", gt=0.0)

    def problems(self) -> Iterator[tuple[str, str]]:
        if self.battery_land_pct > self.battery_rtl_pct:
            yield "battery_land_pct", f"exceeds battery_rtl_pct = {self.battery_rtl_pct:g}"


@dataclass(frozen=True, slots=True)
class ModelOffsetSection:
    """[sim.model_offset]: H-Alt-like error of the plant model handed to the app (DESIGN.md)."""

    offset_m: float = opt(2.0, "horizontal rigid offset of the model [m]", min=0.0, max=50.0)
    yaw_deg: float = opt(0.5, "rigid yaw error of the model [deg]", min=-10.0, max=10.0)
    height_m: float = opt(1.0, "height error of the model [m]", min=-20.0, max=20.0)
    bench_jitter_m: float = opt(0.1, "per-bench random displacement (1 sigma) [m]", min=0.0, max=2.0)


@dataclass(frozen=True, slots=True)
class RenderSection:
    """[sim.render]: rendering of the simulated camera."""

    lighting: Literal["sun", "overcast", "random"] = opt("sun", "sun = from sun position at mission.time")
    exposure_ev: float = opt(0.0, "exposure bias [EV]", min=-4.0, max=4.0)
    noise_sigma: float = opt(2.0, "sensor noise (1 sigma) [8-bit levels]", min=0.0, max=50.0)
    motion_blur: bool = opt(True, "blur along the image motion during the exposure")


@dataclass(frozen=True, slots=True)
class SimSection:
    """[sim]: the embedded simulator and the synthetic world."""

    seed: int = opt(0, "seed of every random choice of the simulation", min=0)
    wind_m_s: float = opt(2.0, "mean wind speed [m/s]", min=0.0, max=30.0)
    wind_from_deg: float = opt(270.0, "wind direction, from north clockwise [deg]", min=0.0, lt=360.0)
    gust_m_s: float = opt(0.0, "gust amplitude [m/s]", min=0.0, max=30.0)
    gnss_noise_m: float = opt(0.3, "GNSS white position noise (1 sigma) [m]", min=0.0, max=20.0)
    gnss_bias_m: float = opt(1.5, "initial GNSS bias, 1 sigma per horizontal axis (vertical 1.5x), "
                                    "then a 300 s Gauss-Markov walk [m]", min=0.0, max=50.0)
    gnss_bias_walk_m_s: float = opt(0.02, "GNSS bias random walk [m/sqrt(s)]", min=0.0, max=5.0)
    baro_drift_m_s: float = opt(0.005, "barometer drift rate [m/s]", min=0.0, max=1.0)
    battery_s: float = opt(1800.0, "flight time from full battery to empty [s]", gt=0.0)
    model_offset: ModelOffsetSection = opt(doc="plant model error", factory=ModelOffsetSection)
    render: RenderSection = opt(doc="rendering", factory=RenderSection)


@dataclass(frozen=True, slots=True)
class OutputSection:
    """[output]: where runs are written."""

    runs_dir: Path = opt(Path("runs"), "run folders go to RUNS_DIR/<utc>-<name>/ (relative to the working directory)")


@dataclass(frozen=True, slots=True)
class MissionConfig:
    """A whole mission file. Only [mission] with `plant` is required; every other key has a default."""

    mission: MissionSection = opt(doc="what, where, when")
    camera: CameraSection = opt(doc="camera", factory=CameraSection)
    detector: DetectorSection = opt(doc="detector", factory=DetectorSection)
    structure: StructureSection = opt(doc="structure", factory=StructureSection)
    tracking: TrackingSection = opt(doc="tracking", factory=TrackingSection)
    localization: LocalizationSection = opt(doc="localization", factory=LocalizationSection)
    planner: PlannerSection = opt(doc="planner", factory=PlannerSection)
    thermal: ThermalSection = opt(doc="thermography", factory=ThermalSection)
    guidance: GuidanceSection = opt(doc="guidance", factory=GuidanceSection)
    safety: SafetySection = opt(doc="safety", factory=SafetySection)
    sim: SimSection = opt(doc="simulator", factory=SimSection)
    output: OutputSection = opt(doc="output", factory=OutputSection)
    source: Path | None = field(default=None, metadata={"doc": "the TOML file this was read from"}, init=True)

    def problems(self) -> Iterator[tuple[str, str]]:
        speed_cap = self.planner.max_move_per_frame_m * self.camera.processing_fps
        if self.planner.max_speed_m_s > speed_cap + 1e-9:
            yield "planner.max_speed_m_s", (
                f"exceeds planner.max_move_per_frame_m * camera.processing_fps = "
                f"{self.planner.max_move_per_frame_m:g} * {self.camera.processing_fps:g} = {speed_cap:.3g} m/s")

    @property
    def name(self) -> str:
        return self.mission.name


_MISSION_KEYS = [f.name for f in dataclasses.fields(MissionConfig) if f.name != "source"]


def mission_from_dict(data: Mapping[str, Any], source: str | Path = "mission.toml") -> MissionConfig:
    """Validate a parsed mission TOML; resolve `mission.plant` and `detector.weights_dir` relative
    to `source` and default `mission.name` to its stem."""
    src = Path(source)
    if "source" in data:
        raise ConfigError(f"{src}: source = {format_value(data['source'])}: unknown key (known: {', '.join(_MISSION_KEYS)})")
    cfg = load_dataclass(MissionConfig, data, str(src))
    m = cfg.mission
    plant = m.plant if m.plant.is_absolute() else (src.parent / m.plant)
    m = dataclasses.replace(m, plant=Path(plant).resolve(), name=m.name or src.stem)
    det = cfg.detector
    if det.weights_dir and not Path(det.weights_dir).is_absolute():
        det = dataclasses.replace(det, weights_dir=str((src.parent / det.weights_dir).resolve()))
    return dataclasses.replace(cfg, mission=m, detector=det, source=src)


def load_mission(path: str | Path) -> MissionConfig:
    """Read and validate a mission TOML.

    Raises
    ------
    ConfigError : unreadable file, invalid TOML, unknown key, wrong type or out-of-range value;
        the message names the file, the dotted key and the value
    """
    return mission_from_dict(read_toml(path), path)


def mission_to_toml(cfg: MissionConfig) -> str:
    """The resolved mission as TOML (what a run folder stores as its resolved config)."""
    d = to_dict(cfg)
    d.pop("source", None)
    return dumps_toml(d)


# --------------------------------------------------------------------------- documentation


def iter_keys(cls: type, prefix: str = "") -> Iterator[tuple[str, str, Any, dict, type]]:
    """(dotted key, type name, default, metadata, section class) of every leaf key of `cls`."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if not f.init or (cls is MissionConfig and f.name == "source"):
            continue
        tp = hints[f.name]
        key = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(tp):
            yield from iter_keys(tp, key + ".")
            continue
        default = f.default if f.default is not _MISSING else _MISSING
        yield key, _type_name(tp), default, dict(f.metadata), cls


def markdown_reference() -> str:
    """The mission key reference (docs/config.md is this text; a test keeps them equal)."""
    lines = [
        "# Mission configuration reference",
        "",
        "<!-- generated by `python -m inspector.config > docs/config.md`; do not edit by hand -->",
        "",
        "A mission is one TOML file (see `missions/*.toml`). Only `[mission] plant` is required;",
        "everything else has the default below. Unknown keys, wrong types and out-of-range values",
        "are rejected with the file, the dotted key and the value, e.g.",
        "`ppa1.toml: camera.fps = -3: must be > 0`. An integer is accepted where a number is",
        "expected; `true`/`false` are never numbers. Check a file with `inspector check FILE`.",
        "",
    ]
    section = None
    for key, tname, default, meta, cls in iter_keys(MissionConfig):
        head = key.rsplit(".", 1)[0]
        if head != section:
            section = head
            lines += ["", f"## [{head}]", "", (cls.__doc__ or "").split(":", 1)[-1].strip(), "",
                      "| key | type | default | range | meaning |", "|---|---|---|---|---|"]
        rng = []
        if "min" in meta:
            rng.append(f">= {meta['min']}")
        if "gt" in meta:
            rng.append(f"> {meta['gt']}")
        if "max" in meta:
            rng.append(f"<= {meta['max']}")
        if "lt" in meta:
            rng.append(f"< {meta['lt']}")
        dflt = "(required)" if default is _MISSING else f"`{format_value(default)}`"
        lines.append(f"| `{key.rsplit('.', 1)[1]}` | {tname} | {dflt} | {', '.join(rng)} | {meta.get('doc', '')} |")
    lines += ["", "Cross-field rules: `camera.processing_fps <= camera.fps`; "
                  "`planner.max_speed_m_s <= planner.max_move_per_frame_m * camera.processing_fps`; "
                  "`planner.standoff_min_m <= planner.standoff_m <= planner.standoff_max_m` (when set); "
                  "`planner.min_height_m < planner.max_height_m`; `safety.battery_land_pct <= safety.battery_rtl_pct`; "
                  "`mission.rows` without repeats.", ""]
    return "\n".join(lines)


if __name__ == "__main__":  # pragma: no cover
    print(markdown_reference(), end="")
