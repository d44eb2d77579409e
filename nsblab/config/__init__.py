"""Lab configuration: the typed schema, loading with clear errors, and the built-in configs."""

from nsblab.config.loader import (
    ConfigError,
    builtin_configs,
    deep_merge,
    load_config,
    resolve_config_path,
    validate_config,
)
from nsblab.config.schema import Camera, Lab, Robot

__all__ = [
    "Camera",
    "ConfigError",
    "Lab",
    "Robot",
    "builtin_configs",
    "deep_merge",
    "load_config",
    "resolve_config_path",
    "validate_config",
]
