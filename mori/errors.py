"""The project's exception hierarchy: every error mori raises on purpose is a MoriError."""


class MoriError(Exception):
    """Base of every error raised by mori."""


class ConfigError(MoriError, ValueError):
    """A configuration value is missing, unknown, of the wrong shape or out of range."""


class DriverError(MoriError, RuntimeError):
    """An arm, gripper or input device failed or refused a command."""


class SafetyError(MoriError, RuntimeError):
    """A safety check stopped the arm."""
