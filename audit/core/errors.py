"""User-facing errors.

Every error a user can fix is an :class:`AuditError`: a one-line message that
names the offending file or value and a hint saying how to fix it. The CLI
turns these (and only these) into exit code ``INPUT_ERROR`` without a
traceback; anything else is a bug.
"""

from __future__ import annotations


class AuditError(Exception):
    """An error the user can fix.

    Parameters
    ----------
    message : str
        What went wrong, naming the file or the value received.
    hint : str, optional
        How to fix it.
    """

    def __init__(self, message: str, hint: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return f"{self.message} ({self.hint})" if self.hint else self.message


class DataError(AuditError):
    """Bad image data or folder layout."""


class ModelError(AuditError):
    """A model file that is missing, unsafe, broken or does not match the data."""


class ConfigError(AuditError):
    """A bad configuration file, rule file or command-line value."""


class PipelineError(AuditError):
    """A distributed run that lost or repeated work: refused, never written."""


class ResultsError(AuditError):
    """A results.json that is missing, invalid or of another schema version."""

