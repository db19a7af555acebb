"""Domain exceptions. The CLI catches `InspectorError` once, prints the message, exits non-zero.

Every message names what the user must fix: the file, the field (dotted key / feature) and
the offending value.
"""


class InspectorError(Exception):
    """Base of every error the user can act on (no traceback is shown for these)."""


class ConfigError(InspectorError):
    """A mission/config TOML is invalid: 'ppa1.toml: camera.fps = -3 must be > 0'."""


class PlantFileError(InspectorError):
    """The plant GeoJSON is invalid: 'plant.geojson: feature 17 (id 0-1-0-7): properties.tilt_deg ...'."""


class FlightFolderError(InspectorError):
    """A flight or run folder is missing a file or has a malformed one."""


class WeightsError(InspectorError):
    """Model weights are missing, corrupt, or do not match the manifest sha256."""


class CameraError(InspectorError):
    """Camera model or frame source problem (bad intrinsics, stalled stream, wrong image shape)."""


class DetectorInputError(InspectorError):
    """An image handed to a detector has the wrong shape or dtype."""


class PlanningError(InspectorError):
    """No valid plan exists (sun too low, glare unavoidable); the message carries the reason per row."""


class VehicleError(InspectorError):
    """The vehicle could not be reached or refused a command."""


class SimulatorError(InspectorError):
    """The embedded simulator was given bad arguments or failed to start."""
