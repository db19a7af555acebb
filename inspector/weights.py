"""Model weights: the manifest (`weights/manifest.toml`) and sha256-verified loading.

Manifest format (one table per model under ``[models]``)::

    [models.unet]
    file = "unet.onnx"                 # relative to the manifest's folder
    sha256 = "3f2a..."                 # of the file's bytes
    kind = "unet"                      # unet | preseg | yolo
    input_width = 480                  # network input [px] (after padding)
    input_height = 272
    content_width = 480                # the resized image inside the input [px]
    content_height = 270
    channels = "rgb"                   # channel order the network expects, values in [0, 1]
    [models.unet.postprocess]          # defaults the detector takes (keys are its arguments)
    threshold = 0.8
    [models.unet.training]             # free-form: command, seed, data, epochs, metrics
    command = "inspector train unet --data data/train --out weights/ --epochs 30 --seed 0"

Loading checks the sha256 and raises :class:`inspector.errors.WeightsError` naming the file
when it is absent, unreadable or different from the manifest.
"""

from __future__ import annotations

import hashlib
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from inspector.errors import WeightsError

MODEL_KINDS = ("unet", "preseg", "yolo")


def default_weights_dir() -> Path:
    """``$INSPECTOR_WEIGHTS`` when set, else the repository's ``weights/`` folder."""
    env = os.environ.get("INSPECTOR_WEIGHTS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "weights"


def sha256_file(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@dataclass(frozen=True, slots=True)
class WeightsEntry:
    """One model of the manifest, with its file resolved to an absolute path."""

    name: str
    path: Path
    sha256: str
    kind: str
    input_width: int
    input_height: int
    content_width: int
    content_height: int
    channels: str = "rgb"
    postprocess: dict = field(default_factory=dict)
    training: dict = field(default_factory=dict)

    def verify(self) -> Path:
        """Check the file exists and its sha256 matches; return the path.

        Raises
        ------
        WeightsError
            naming the file (absent, unreadable, or sha256 mismatch with both digests).
        """
        return verify_file(self.path, self.sha256, what=f"weights {self.name!r}")


def verify_file(path: str | Path, sha256: str | None, what: str = "weights") -> Path:
    """Check `path` exists (and matches `sha256` when given); return it as a Path."""
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"{what}: file {p} is missing (run `inspector train` or restore weights/ from git)")
    if sha256:
        try:
            got = sha256_file(p)
        except OSError as e:
            raise WeightsError(f"{what}: cannot read {p}: {e}") from None
        if got.lower() != str(sha256).lower():
            raise WeightsError(
                f"{what}: {p} is corrupt or not the file of the manifest: sha256 {got} != expected {sha256}"
            )
    return p


def _int_field(d: dict, key: str, where: str, default: int | None = None) -> int:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
        raise WeightsError(f"{where}.{key} = {v!r} must be a positive integer")
    return v


@dataclass(frozen=True, slots=True)
class Manifest:
    """All models listed by one manifest file."""

    path: Path
    models: dict  # name -> WeightsEntry

    def entry(self, name: str) -> WeightsEntry:
        if name not in self.models:
            have = ", ".join(sorted(self.models)) or "none"
            raise WeightsError(f"{self.path}: no model {name!r} in the manifest (have: {have})")
        return self.models[name]


def load_manifest(path: str | Path | None = None) -> Manifest:
    """Read and validate a manifest (default: ``default_weights_dir()/manifest.toml``).

    Raises
    ------
    WeightsError
        for a missing or malformed manifest, naming the file and the key.
    """
    p = Path(path) if path is not None else default_weights_dir() / "manifest.toml"
    if p.is_dir():
        p = p / "manifest.toml"
    if not p.is_file():
        raise WeightsError(f"weights manifest {p} is missing")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise WeightsError(f"{p}: not valid TOML: {e}") from None
    models_raw = data.get("models", {})
    if not isinstance(models_raw, dict):
        raise WeightsError(f"{p}: [models] must be a table")
    models: dict[str, WeightsEntry] = {}
    for name, m in models_raw.items():
        where = f"{p}: models.{name}"
        if not isinstance(m, dict):
            raise WeightsError(f"{where} must be a table")
        for key in ("file", "sha256", "kind"):
            if not isinstance(m.get(key), str) or not m.get(key):
                raise WeightsError(f"{where}.{key} = {m.get(key)!r} must be a non-empty string")
        if m["kind"] not in MODEL_KINDS:
            raise WeightsError(f"{where}.kind = {m['kind']!r} is not one of {', '.join(MODEL_KINDS)}")
        iw = _int_field(m, "input_width", where)
        ih = _int_field(m, "input_height", where)
        models[name] = WeightsEntry(
            name=name,
            path=(p.parent / m["file"]).resolve(),
            sha256=m["sha256"],
            kind=m["kind"],
            input_width=iw,
            input_height=ih,
            content_width=_int_field(m, "content_width", where, iw),
            content_height=_int_field(m, "content_height", where, ih),
            channels=str(m.get("channels", "rgb")),
            postprocess=dict(m.get("postprocess", {})),
            training=dict(m.get("training", {})),
        )
    return Manifest(p, models)


def resolve_weights(name: str, manifest: str | Path | None = None) -> WeightsEntry:
    """Manifest entry `name` with its file verified (exists, sha256 matches)."""
    e = load_manifest(manifest).entry(name)
    e.verify()
    return e


def onnx_session(path: str | Path, threads: int = 2) -> Any:
    """An onnxruntime CPU session with `threads` intra-op threads.

    Raises
    ------
    WeightsError
        when the file is missing or is not a loadable ONNX model (naming the file).
    """
    import onnxruntime as ort

    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"weights file {p} is missing")
    if threads < 1:
        raise WeightsError(f"threads = {threads} must be >= 1")
    so = ort.SessionOptions()
    so.intra_op_num_threads = int(threads)
    so.inter_op_num_threads = 1
    # onnxruntime's idle workers spin after each run and steal the second core from the CV
    # stages that follow (measured: CV right after inference 131-135 ms wall with spinning,
    # 53-67 ms without, on the loaded 2-core machine). Inference is a few ms: let them sleep.
    so.add_session_config_entry("session.intra_op.allow_spinning", "0")
    so.add_session_config_entry("session.inter_op.allow_spinning", "0")
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    try:
        return ort.InferenceSession(str(p), sess_options=so, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf types
        raise WeightsError(f"weights file {p} is not a loadable ONNX model: {str(e).splitlines()[0]}") from None


def write_manifest_entry(manifest_path: str | Path, name: str, entry: dict[str, Any]) -> None:
    """Insert or replace ``[models.<name>]`` in a manifest (used by `inspector train`)."""
    p = Path(manifest_path)
    data: dict[str, Any] = {}
    if p.is_file():
        data = tomllib.loads(p.read_text())
    data.setdefault("models", {})[name] = entry
    p.write_text(_dump_toml(data))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    """Minimal TOML writer for nested tables of scalars/lists (no external dependency)."""
    scalars = {k: v for k, v in data.items() if not isinstance(v, dict)}
    tables = {k: v for k, v in data.items() if isinstance(v, dict)}
    lines = []
    if prefix and scalars:
        lines.append(f"[{prefix}]")
    for k, v in scalars.items():
        lines.append(f"{k} = {_toml_value(v)}")
    if lines:
        lines.append("")
    for k, v in tables.items():
        lines.append(_dump_toml(v, f"{prefix}.{k}" if prefix else k))
    return "\n".join(lines)


def open_model(model: str, weights: str | Path | None, sha256: str | None, manifest: str | Path | None,
               threads: int) -> tuple["WeightsEntry | None", Path, Any, Any]:
    """Resolve, verify and open one ONNX model: the manifest entry `model` when `weights` is None,
    else the explicit file (checked against `sha256` when given).

    Returns (manifest entry or None, path, onnxruntime session, its first input). Every failure is
    a WeightsError naming the file, including a first input that is not 4-D (N, C, H, W).
    """
    entry = None
    if weights is None:
        entry = load_manifest(manifest).entry(model)
        path = entry.verify()
    else:
        path = verify_file(weights, sha256, what=f"{model} weights")
    path = Path(path)
    session = onnx_session(path, threads)
    inp = session.get_inputs()[0]
    if len(inp.shape) != 4:
        raise WeightsError(f"{path}: input {inp.name} has shape {inp.shape}, expected (1, 3, H, W)")
    return entry, path, session, inp
