"""One exception family; `cli.py` turns each into a one-line message and exit code 2."""


class TunnelgraphError(Exception):
    """Base of every error the user can fix (bad config, bad survey, bad log)."""


class ConfigError(TunnelgraphError):
    """A config file is missing, is not YAML, or fails validation."""


class SurveyFormatError(TunnelgraphError):
    """A survey directory does not follow the documented format."""


class TelemetryError(TunnelgraphError):
    """A telemetry log cannot be read."""


class CalibrationError(TunnelgraphError):
    """A calibration cannot be made from the given images, board or settings."""
