"""Exceptions whose messages name the file, field or plugin at fault."""

from __future__ import annotations


class LiveposeError(Exception):
    """Base class of livepose's own errors."""


class PluginError(LiveposeError):
    """A plugin misbehaved (bad hook result, import failure)."""


class DuplicateNameError(PluginError):
    """Two plugins registered the same method, dataset, stream or strategy name."""


class UnknownNameError(LiveposeError, KeyError):
    """A ``method=`` (or dataset, stream, strategy) name that no plugin registered."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class DataFormatError(LiveposeError, ValueError):
    """A data file is missing or malformed; the message names the file (and line)."""


class ConfigError(LiveposeError, ValueError):
    """A config value is missing or out of range; the message names the field."""


class OutputError(LiveposeError):
    """An output file or folder cannot be written (read-only, full disk, a file in the way); the message names it."""
