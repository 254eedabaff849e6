"""Errors the library raises. The CLI maps every ``CograspError`` to its ``exit_code`` (1;
130 for an interruption) and prints its message; anything else is a bug and keeps its
traceback."""

from __future__ import annotations


class CograspError(Exception):
    """A known failure caused by input, configuration or data; its message is for the user."""

    exit_code = 1


class Interrupted(CograspError):
    """The user stopped the work (Ctrl-C); what was finished is kept."""

    exit_code = 130  # 128 + SIGINT, what shells report for Ctrl-C


class MeshError(CograspError):
    """A mesh file is missing, unreadable, empty, non-finite or in the wrong units."""


class ConfigError(CograspError):
    """A configuration file or option has an unknown key or an invalid value."""


class DataError(CograspError):
    """A data file or folder is missing, in the wrong layout, or cannot be fetched."""


class SchemaError(CograspError):
    """A stored file does not match the schema it declares (or declares an unknown one)."""


class SelectorError(CograspError):
    """An object selector matches nothing or names an unknown object."""


class StageError(CograspError):
    """One or more objects failed in a stage; carries the per-object errors."""

    def __init__(self, stage: str, failures: dict[str, str]):
        self.stage = stage
        self.failures = dict(failures)
        lines = "; ".join(f"{k}: {v}" for k, v in sorted(self.failures.items()))
        super().__init__(f"{stage}: {len(self.failures)} object(s) failed: {lines}")
