"""Inspector: autonomous PV power-plant inspection with visual localization via semantic structures."""

__version__ = "0.1.0"
