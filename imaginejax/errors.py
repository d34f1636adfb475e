"""Errors raised on bad input. Each names the file, key or record at fault."""


class ImagineJaxError(Exception):
    """Base class of all imaginejax input errors."""


class DataError(ImagineJaxError, ValueError):
    """A data file (episodes, graphs, features, flags) is malformed or inconsistent."""


class CheckpointError(ImagineJaxError, ValueError):
    """A checkpoint is missing tensors, has unexpected or mis-shaped ones, or cannot be read safely."""


class ConfigError(ImagineJaxError, ValueError):
    """A configuration value is invalid."""
