"""Flight folders (DESIGN.md): what a camera + autopilot log becomes; replay and eval read it.

```
flight.toml      name, source = "sim"|"real", fps, inspected_row, notes (+ any extra keys)
camera.json      CameraModel
plant.geojson    the model the app is given
frames/          000000.jpg ...
frames.csv       frame,t_s,file
telemetry.csv    t_s,lat_deg,lon_deg,alt_m,vn_m_s,ve_m_s,vd_m_s,roll_deg,pitch_deg,yaw_deg,
                 gimbal_roll_deg,gimbal_pitch_deg,gimbal_yaw_deg
truth/           poses.csv, visible.csv, gaps.csv (optional; unknown files ignored)
```

`FlightFolderWriter` writes as it goes (every row flushed) so a crash loses nothing;
`read_flight` validates and loads a folder into a frozen `Flight`. Readers ignore unknown keys in
flight.toml, unknown columns in the CSVs and unknown files. Errors are `FlightFolderError`
naming the file, the line and the column.
"""

from __future__ import annotations

import csv
import io
import math
import shutil
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from inspector.camera import CameraModel
from inspector.errors import CameraError, FlightFolderError
from inspector.types import Pose

FRAMES_COLUMNS = ("frame", "t_s", "file")
TELEMETRY_COLUMNS = ("t_s", "lat_deg", "lon_deg", "alt_m", "vn_m_s", "ve_m_s", "vd_m_s", "roll_deg", "pitch_deg",
                     "yaw_deg", "gimbal_roll_deg", "gimbal_pitch_deg", "gimbal_yaw_deg")
POSES_COLUMNS = ("frame", "t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz")
VISIBLE_COLUMNS = ("frame", "module_id", "u0", "v0", "u1", "v1", "u2", "v2", "u3", "v3")
GAPS_COLUMNS = ("frame", "row", "bench_a", "bench_b", "u_px", "v_px")
_ANGLE_COLUMNS = ("roll_deg", "pitch_deg", "yaw_deg", "gimbal_roll_deg", "gimbal_pitch_deg", "gimbal_yaw_deg")
_YAW_COLUMNS = ("yaw_deg", "gimbal_yaw_deg", "roll_deg", "gimbal_roll_deg")  # may wrap at +-180 / 0-360


# --------------------------------------------------------------------------- data


@dataclass(frozen=True, slots=True)
class FrameTable:
    """frames.csv: frame numbers, capture times [s] and files relative to the flight folder."""

    frame: np.ndarray  # (N,) int
    t_s: np.ndarray  # (N,)
    file: tuple[str, ...]

    def __len__(self) -> int:
        return int(self.frame.size)


@dataclass(frozen=True, slots=True)
class TelemetrySample:
    """One (interpolated) telemetry state. Angles [deg] Z-Y-X, yaw from north in [0, 360)."""

    t_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    vn_m_s: float
    ve_m_s: float
    vd_m_s: float
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    gimbal_roll_deg: float
    gimbal_pitch_deg: float
    gimbal_yaw_deg: float


@dataclass(frozen=True, slots=True)
class Telemetry:
    """telemetry.csv as arrays, one per column (NaN where a field was empty, e.g. GNSS dropouts)."""

    columns: dict  # name -> (M,) float array, TELEMETRY_COLUMNS at least

    @property
    def t_s(self) -> np.ndarray:
        return self.columns["t_s"]

    def __len__(self) -> int:
        return int(self.t_s.size)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def at(self, t_s: float) -> TelemetrySample:
        """Linear interpolation at `t_s` (clamped to the log's span); angles unwrapped first so a
        yaw crossing 0/360 or +-180 interpolates the short way. NaN samples are skipped per column."""
        t = self.t_s
        if t.size == 0:
            raise FlightFolderError("telemetry.csv has no rows to interpolate")
        out = {"t_s": float(t_s)}
        for name in TELEMETRY_COLUMNS[1:]:
            y = self.columns[name]
            ok = np.isfinite(y)
            if not ok.any():
                out[name] = float("nan")
                continue
            tt, yy = t[ok], y[ok]
            if name in _YAW_COLUMNS:
                yy = np.degrees(np.unwrap(np.radians(yy)))
            v = float(np.interp(t_s, tt, yy))
            if name in ("yaw_deg", "gimbal_yaw_deg"):
                v %= 360.0
            elif name in _YAW_COLUMNS:
                v = (v + 180.0) % 360.0 - 180.0
            out[name] = v
        return TelemetrySample(**out)


@dataclass(frozen=True, slots=True)
class GapRow:
    """One visible bench gap in one frame (truth/gaps.csv)."""

    row: int
    bench_a: int
    bench_b: int
    u_px: float
    v_px: float


@dataclass(frozen=True, slots=True)
class FlightTruth:
    """Simulator truth. Poses are T_model_from_cam (frame of plant.geojson).

    pose_frame, pose_t_s, position_m (N, 3), q_wxyz (N, 4): truth/poses.csv
    visible : frame -> (ids tuple, corners (K, 4, 2) px): truth/visible.csv
    gaps : frame -> tuple of GapRow: truth/gaps.csv
    """

    pose_frame: np.ndarray
    pose_t_s: np.ndarray
    position_m: np.ndarray
    q_wxyz: np.ndarray
    visible: dict = field(default_factory=dict)
    gaps: dict = field(default_factory=dict)

    def pose(self, frame: int) -> Pose:
        """Truth pose of a frame number (KeyError if the frame has none)."""
        idx = np.flatnonzero(self.pose_frame == frame)
        if idx.size == 0:
            raise KeyError(f"no truth pose for frame {frame}")
        i = int(idx[0])
        return Pose.from_quat(self.position_m[i], self.q_wxyz[i])

    def visible_in(self, frame: int) -> tuple[tuple[str, ...], np.ndarray]:
        return self.visible.get(frame, ((), np.zeros((0, 4, 2))))

    def gaps_in(self, frame: int) -> tuple[GapRow, ...]:
        return self.gaps.get(frame, ())


@dataclass(frozen=True, slots=True)
class Flight:
    """A flight folder read into memory (images stay on disk).

    path : the folder; meta : flight.toml as a dict (unknown keys kept); camera : CameraModel;
    plant_path : plant.geojson; frames : FrameTable; telemetry : Telemetry; truth : FlightTruth or None
    """

    path: Path
    meta: dict
    camera: CameraModel
    plant_path: Path
    frames: FrameTable
    telemetry: Telemetry
    truth: FlightTruth | None = None

    @property
    def name(self) -> str:
        return str(self.meta.get("name", self.path.name))

    @property
    def fps(self) -> float:
        return float(self.meta["fps"])

    @property
    def inspected_row(self) -> int | None:
        r = self.meta.get("inspected_row")
        return None if r is None else int(r)

    def telemetry_at(self, t_s: float) -> TelemetrySample:
        """Telemetry interpolated at `t_s` [s] (yaw wrap handled)."""
        return self.telemetry.at(t_s)

    def frame_path(self, i: int) -> Path:
        """Path of the i-th frame in frames.csv order."""
        return self.path / self.frames.file[i]

    def load_frame(self, i: int) -> np.ndarray:
        """The i-th frame as BGR uint8 (CameraError if unreadable)."""
        import cv2

        p = self.frame_path(i)
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise FlightFolderError(f"{p}: cannot read image (frames.csv row {i + 2})")
        return img


# --------------------------------------------------------------------------- writing


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"TOML cannot hold {v}")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"cannot write {type(v).__name__} to TOML")


def toml_dumps(d: dict) -> str:
    """Minimal TOML writer: scalars, lists and one level of tables."""
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        elif v is not None:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, t in tables:
        lines.append("")
        lines.append(f"[{k}]")
        lines.extend(f"{kk} = {_toml_value(vv)}" for kk, vv in t.items() if vv is not None)
    return "\n".join(lines) + "\n"


def _fmt(v: float, nd: int) -> str:
    return "" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


class FlightFolderWriter:
    """Writes a DESIGN.md flight folder incrementally (each CSV row is flushed as written).

    Parameters
    ----------
    path : the folder to create
    overwrite : allow writing into an existing non-empty folder (its old contents are removed)
    image_ext : "jpg" or "png" for frames
    jpeg_quality : JPEG quality [0-100]
    """

    def __init__(self, path: str | Path, overwrite: bool = False, image_ext: str = "jpg", jpeg_quality: int = 92) -> None:
        self.path = Path(path)
        if image_ext not in ("jpg", "png"):
            raise FlightFolderError(f"{self.path}: image_ext = {image_ext!r} must be 'jpg' or 'png'")
        if self.path.exists() and any(self.path.iterdir()):
            if not overwrite:
                raise FlightFolderError(f"{self.path}: folder exists and is not empty (use overwrite)")
            if not (self.path / "flight.toml").exists() and not (self.path / "frames.csv").exists():
                raise FlightFolderError(f"{self.path}: refusing to overwrite a folder that is not a flight folder")
            shutil.rmtree(self.path)
        (self.path / "frames").mkdir(parents=True, exist_ok=True)
        self.image_ext = image_ext
        self.jpeg_quality = int(jpeg_quality)
        self._files: dict[str, io.TextIOBase] = {}
        self._n_frames = 0

    # -------------------------------------------------------------- helpers
    def _csv(self, rel: str, header: Sequence[str]):
        f = self._files.get(rel)
        if f is None:
            p = self.path / rel
            p.parent.mkdir(parents=True, exist_ok=True)
            f = open(p, "w", newline="")
            f.write(",".join(header) + "\n")
            f.flush()
            self._files[rel] = f
        return f

    def _row(self, rel: str, header: Sequence[str], values: Sequence[str]) -> None:
        f = self._csv(rel, header)
        f.write(",".join(values) + "\n")
        f.flush()

    # -------------------------------------------------------------- metadata
    def write_meta(self, name: str, source: str, fps: float, inspected_row: int | None = None, notes: str = "",
                   **extra) -> None:
        """flight.toml; `extra` keys (scalars or one-level dicts) are written too."""
        if source not in ("sim", "real"):
            raise FlightFolderError(f"{self.path / 'flight.toml'}: source = {source!r} must be 'sim' or 'real'")
        if not (fps > 0):
            raise FlightFolderError(f"{self.path / 'flight.toml'}: fps = {fps} must be > 0")
        d = {"name": name, "source": source, "fps": float(fps), "inspected_row": inspected_row, "notes": notes}
        d.update(extra)
        (self.path / "flight.toml").write_text(toml_dumps(d))

    def write_camera(self, cam: CameraModel) -> None:
        cam.save(self.path / "camera.json")

    def write_plant(self, plant) -> None:
        """plant.geojson from an `inspector.plant.Plant` (the model the app is given)."""
        from inspector.plant import save_plant

        save_plant(plant, self.path / "plant.geojson")

    def write_truth_file(self, name: str, text: str) -> None:
        """An extra file in truth/ (e.g. offset.json); readers ignore unknown truth files."""
        p = self.path / "truth" / name
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)

    # -------------------------------------------------------------- streams
    def add_frame(self, frame: int, t_s: float, image: np.ndarray) -> str:
        """Write frames/NNNNNN.<ext> and its frames.csv row; returns the relative file name."""
        import cv2

        if image.dtype != np.uint8 or image.ndim not in (2, 3):
            raise FlightFolderError(f"frame {frame}: image must be uint8 HxW(x3), got {image.dtype} {image.shape}")
        rel = f"frames/{int(frame):06d}.{self.image_ext}"
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality] if self.image_ext == "jpg" else []
        if not cv2.imwrite(str(self.path / rel), image, params):
            raise FlightFolderError(f"{self.path / rel}: could not write image")
        self._row("frames.csv", FRAMES_COLUMNS, (str(int(frame)), f"{t_s:.6f}", rel))
        self._n_frames += 1
        return rel

    def add_telemetry(self, sample: TelemetrySample) -> None:
        vals = [f"{sample.t_s:.6f}", _fmt(sample.lat_deg, 9), _fmt(sample.lon_deg, 9), _fmt(sample.alt_m, 4)]
        vals += [_fmt(getattr(sample, c), 4) for c in TELEMETRY_COLUMNS[4:]]
        self._row("telemetry.csv", TELEMETRY_COLUMNS, vals)

    def add_truth_pose(self, frame: int, t_s: float, pose: Pose) -> None:
        """truth/poses.csv row: T_model_from_cam (the caller expresses the pose in the model frame)."""
        q = pose.q_wxyz
        p = pose.position_m
        self._row("truth/poses.csv", POSES_COLUMNS, [str(int(frame)), f"{t_s:.6f}"] + [f"{v:.6f}" for v in p]
                  + [f"{v:.9f}" for v in q])

    def add_visible(self, frame: int, ids: Sequence[str], corners_px: np.ndarray) -> None:
        """truth/visible.csv rows: modules fully inside the image (distorted px, TL TR BR BL)."""
        f = self._csv("truth/visible.csv", VISIBLE_COLUMNS)
        c = np.asarray(corners_px, float).reshape(-1, 4, 2)
        if len(ids) != c.shape[0]:
            raise ValueError(f"{len(ids)} ids but {c.shape[0]} corner sets")
        for mid, q in zip(ids, c):
            f.write(f"{int(frame)},{mid}," + ",".join(f"{v:.3f}" for v in q.ravel()) + "\n")
        f.flush()

    def add_gaps(self, frame: int, gaps: Iterable) -> None:
        """truth/gaps.csv rows; each gap has row, bench_a, bench_b, u_px, v_px attributes."""
        f = self._csv("truth/gaps.csv", GAPS_COLUMNS)
        for g in gaps:
            f.write(f"{int(frame)},{int(g.row)},{int(g.bench_a)},{int(g.bench_b)},{g.u_px:.3f},{g.v_px:.3f}\n")
        f.flush()

    def ensure_truth_files(self) -> None:
        """Create truth CSVs with headers even when no row was written (a valid empty table)."""
        self._csv("truth/poses.csv", POSES_COLUMNS)
        self._csv("truth/visible.csv", VISIBLE_COLUMNS)
        self._csv("truth/gaps.csv", GAPS_COLUMNS)

    def close(self) -> None:
        self._csv("frames.csv", FRAMES_COLUMNS)
        self._csv("telemetry.csv", TELEMETRY_COLUMNS)
        for f in self._files.values():
            f.close()
        self._files.clear()

    def __enter__(self) -> "FlightFolderWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- reading


def _read_table(path: Path, required: Sequence[str], kinds: dict, optional: bool = False):
    """Parse a CSV into {column: list}; kinds maps column -> 'int' | 'float' | 'str' | 'float?' (empty -> NaN)."""
    if not path.exists():
        if optional:
            return None
        raise FlightFolderError(f"{path}: file not found")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise FlightFolderError(f"{path}: cannot read ({e})") from None
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        raise FlightFolderError(f"{path}: file is empty (expected header {','.join(required)})") from None
    header = [h.strip() for h in header]
    missing = [c for c in required if c not in header]
    if missing:
        raise FlightFolderError(f"{path}: line 1: missing column(s) {', '.join(missing)} (header: {','.join(header)})")
    pos = {c: header.index(c) for c in required}
    out = {c: [] for c in required}
    for ln, row in enumerate(reader, start=2):
        if not row or all(not x.strip() for x in row):
            continue
        if len(row) < len(header):
            raise FlightFolderError(f"{path}: line {ln}: {len(row)} fields, expected {len(header)}")
        for c in required:
            s = row[pos[c]].strip()
            kind = kinds.get(c, "float")
            try:
                if kind == "int":
                    v = int(s)
                elif kind == "str":
                    if not s:
                        raise ValueError
                    v = s
                elif kind == "float?" and s == "":
                    v = float("nan")
                else:
                    v = float(s)
                    if not math.isfinite(v):
                        raise ValueError
            except ValueError:
                what = {"int": "an integer", "str": "a non-empty string"}.get(kind, "a finite number")
                raise FlightFolderError(f"{path}: line {ln}, column {pos[c] + 1} ({c}): {s!r} is not {what}") from None
            out[c].append(v)
    return out


def read_flight(path: str | Path, truth: bool = True) -> Flight:
    """Read and validate a flight folder.

    Parameters
    ----------
    path : the flight folder
    truth : also read truth/ when present

    Raises
    ------
    FlightFolderError naming the file, line and column of the first problem
    """
    root = Path(path)
    if not root.is_dir():
        raise FlightFolderError(f"{root}: flight folder not found")
    meta_p = root / "flight.toml"
    if not meta_p.exists():
        raise FlightFolderError(f"{meta_p}: file not found")
    try:
        meta = tomllib.loads(meta_p.read_text())
    except tomllib.TOMLDecodeError as e:
        raise FlightFolderError(f"{meta_p}: not valid TOML ({e})") from None
    fps = meta.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not fps > 0:
        raise FlightFolderError(f"{meta_p}: fps = {fps!r} must be a number > 0")
    if meta.get("source", "real") not in ("sim", "real"):
        raise FlightFolderError(f"{meta_p}: source = {meta.get('source')!r} must be 'sim' or 'real'")
    ir = meta.get("inspected_row")
    if ir is not None and (isinstance(ir, bool) or not isinstance(ir, int) or ir < 0):
        raise FlightFolderError(f"{meta_p}: inspected_row = {ir!r} must be an integer >= 0")
    try:
        cam = CameraModel.load(root / "camera.json")
    except CameraError as e:
        raise FlightFolderError(str(e)) from None
    plant_p = root / "plant.geojson"
    if not plant_p.exists():
        raise FlightFolderError(f"{plant_p}: file not found")

    fr = _read_table(root / "frames.csv", FRAMES_COLUMNS, {"frame": "int", "t_s": "float", "file": "str"})
    frames = FrameTable(np.asarray(fr["frame"], int), np.asarray(fr["t_s"], float), tuple(fr["file"]))
    if len(frames) and np.any(np.diff(frames.t_s) < 0):
        ln = int(np.flatnonzero(np.diff(frames.t_s) < 0)[0]) + 3
        raise FlightFolderError(f"{root / 'frames.csv'}: line {ln}, column 2 (t_s): time goes backwards")
    if len(set(frames.frame.tolist())) != len(frames):
        raise FlightFolderError(f"{root / 'frames.csv'}: duplicate frame numbers")

    kinds = {c: "float?" for c in TELEMETRY_COLUMNS}
    kinds["t_s"] = "float"
    te = _read_table(root / "telemetry.csv", TELEMETRY_COLUMNS, kinds)
    tel = Telemetry({c: np.asarray(v, float) for c, v in te.items()})
    if len(tel) > 1 and np.any(np.diff(tel.t_s) < 0):
        ln = int(np.flatnonzero(np.diff(tel.t_s) < 0)[0]) + 3
        raise FlightFolderError(f"{root / 'telemetry.csv'}: line {ln}, column 1 (t_s): time goes backwards")

    tr = None
    if truth and (root / "truth").is_dir():
        tr = _read_truth(root / "truth")
    return Flight(root, meta, cam, plant_p, frames, tel, tr)


def _read_truth(tdir: Path) -> FlightTruth:
    po = _read_table(tdir / "poses.csv", POSES_COLUMNS, {"frame": "int"}, optional=True)
    if po is None:
        po = {c: [] for c in POSES_COLUMNS}
    q = np.asarray([po["qw"], po["qx"], po["qy"], po["qz"]], float).T.reshape(-1, 4)
    if q.size and np.any(np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-3):
        i = int(np.flatnonzero(np.abs(np.linalg.norm(q, axis=1) - 1.0) > 1e-3)[0])
        raise FlightFolderError(f"{tdir / 'poses.csv'}: line {i + 2}: quaternion is not unit length")
    visible: dict = {}
    vi = _read_table(tdir / "visible.csv", VISIBLE_COLUMNS, {"frame": "int", "module_id": "str"}, optional=True)
    if vi is not None:
        uv = np.asarray([vi[c] for c in VISIBLE_COLUMNS[2:]], float).T.reshape(-1, 4, 2)
        fr = np.asarray(vi["frame"], int)
        ids = vi["module_id"]
        for f in np.unique(fr):
            sel = np.flatnonzero(fr == f)
            visible[int(f)] = (tuple(ids[i] for i in sel), uv[sel])
    gaps: dict = {}
    ga = _read_table(tdir / "gaps.csv", GAPS_COLUMNS, {"frame": "int", "row": "int", "bench_a": "int", "bench_b": "int"},
                     optional=True)
    if ga is not None:
        for i, f in enumerate(ga["frame"]):
            gaps.setdefault(int(f), []).append(GapRow(ga["row"][i], ga["bench_a"][i], ga["bench_b"][i],
                                                      ga["u_px"][i], ga["v_px"][i]))
        gaps = {k: tuple(v) for k, v in gaps.items()}
    return FlightTruth(np.asarray(po["frame"], int), np.asarray(po["t_s"], float),
                       np.asarray([po["x_m"], po["y_m"], po["z_m"]], float).T.reshape(-1, 3), q, visible, gaps)
