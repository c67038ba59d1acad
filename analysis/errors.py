"""Errors and warnings raised by `analysis`: one root, a small subclass per kind."""


class Error(Exception):
    """Root of every error `analysis` raises on purpose."""


class SchemaError(Error, ValueError):
    """The database lacks a table or column the analysis needs."""


class NoDataError(Error, ValueError):
    """There is nothing to analyse (no completed, non-practice trials)."""


class MissingCellsError(Error, ValueError):
    """A participant x method cell is empty and the chosen policy is to refuse."""


class InvalidOptionError(Error, ValueError):
    """An analysis option (exclusion, policy name) is malformed or unknown."""


class ManifestError(InvalidOptionError):
    """A sweep's manifest.json is missing or malformed."""


class AnalysisWarning(UserWarning):
    """Something the reader of the report must know about (missing cells, exclusions)."""
