"""One way to reach an MLflow tracking server or store (for the registry that models come
from and the runs audits are logged to): quiet, quick to fail, with one-line reasons."""

from __future__ import annotations

import logging
import os
from urllib.parse import urlsplit

from audit.core.errors import AuditError, ConfigError

_PIP_HINT = "pip install 'waste-audit[mlflow]'"


class TrackingError(AuditError):
    """MLflow unreachable, a name or version that does not exist, or no permission."""


def mlflow_reason(exc: BaseException) -> str:
    """An MLflow (or requests, or database) error as one short line."""
    text = getattr(exc, "message", None) or str(exc) or type(exc).__name__
    first = next((line.strip() for line in str(text).splitlines() if line.strip()), "")
    return first[:200] or type(exc).__name__


def _short(full: str, reason: str) -> str:
    """The cause of a failed connection without the request that failed, which names the
    URI again and cuts the cause off ("Max retries exceeded with url: ...")."""
    import re

    for pattern in (r"Connection refused", r"Name or service not known",
                    r"timed out", r"No route to host", r"Temporary failure in name resolution",
                    r"certificate verify failed"):
        if re.search(pattern, full, re.IGNORECASE):
            return pattern.lower()
    if "Max retries exceeded" in full:
        return "no answer"
    return reason


def _quiet() -> None:
    # MLflow logs its database migrations and prints artifact progress bars: not the
    # user's business in a CI log. A dead server must fail in seconds, not minutes of
    # retries, unless the user asked for more.
    for name in ("mlflow", "alembic", "urllib3"):
        logging.getLogger(name).setLevel(logging.ERROR)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "1")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "1")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "20")


def tracking_uri(configured: str | None) -> str:
    """The URI to use: the configured one, else $MLFLOW_TRACKING_URI, else MLflow's
    default; ConfigError for one that embeds a password (it would be written into
    results.json: MLflow reads MLFLOW_TRACKING_USERNAME / _PASSWORD instead)."""
    import mlflow

    uri = configured or os.environ.get("MLFLOW_TRACKING_URI") or mlflow.get_tracking_uri()
    parts = urlsplit(uri)
    if parts.password:
        shown = parts._replace(netloc=f"***@{parts.hostname or ''}").geturl()
        raise ConfigError(f"the MLflow tracking URI {shown} holds a password",
                          "set MLFLOW_TRACKING_USERNAME and MLFLOW_TRACKING_PASSWORD instead")
    return uri


def connect(configured: str | None, what: str):
    """(an MlflowClient on the tracking and registry URI, that URI), checked to answer
    with one cheap call; TrackingError naming ``what`` and the URI when it does not."""
    try:
        import mlflow  # noqa: F401
    except ImportError:
        raise TrackingError(f"{what} needs MLflow, which is not installed", _PIP_HINT) from None
    _quiet()
    uri = tracking_uri(configured)
    try:
        client = _answering(uri)
    except Exception as exc:  # requests, SQLAlchemy and MLflow raise many unrelated types
        reason = mlflow_reason(exc)
        if "MLFLOW_ALLOW_FILE_STORE" in str(exc):  # MLflow 3: file stores are read-only
            import mlflow

            where = uri.removeprefix("file://") or "./mlruns"
            raise TrackingError(f"{what}: MLflow {mlflow.__version__} no longer writes to a "
                                f"file store such as {uri}",
                                f"log to a database store, e.g. sqlite:///{where.rstrip('/')}"
                                ".db (`mlflow migrate-filestore` moves old runs there), or "
                                "set MLFLOW_ALLOW_FILE_STORE=true to keep using the file "
                                "store") from None
        if refused(exc):
            raise TrackingError(f"{what}: MLflow at {uri} refused access ({reason})",
                                "set MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD (or "
                                "MLFLOW_TRACKING_TOKEN) of an account allowed to use it"
                                ) from None
        why = _short(str(exc), reason)
        raise TrackingError(f"{what}: MLflow at {uri} cannot be reached ({why})",
                            "check the tracking URI and that the server runs") from None
    return client, uri


def _answering(uri: str):
    """A client that answered one cheap call. Opening a SQLite store creates or migrates
    its tables, and two MLflow processes doing that at once leave it broken for good
    (measured: "table _alembic_tmp_latest_metrics already exists" ever after), so audits
    open one under a lock file beside it: concurrent audits may share one store."""
    import contextlib

    from mlflow import MlflowClient

    guard = contextlib.nullcontext()
    if uri.startswith("sqlite:///"):
        from filelock import FileLock

        guard = FileLock(uri[len("sqlite:///"):] + ".lock", timeout=300)
    with guard:
        client = MlflowClient(tracking_uri=uri, registry_uri=uri)
        client.search_experiments(max_results=1)
    return client


def refused(exc: BaseException) -> bool:
    """An authentication or permission refusal (HTTP 401/403, PERMISSION_DENIED)."""
    code = getattr(exc, "error_code", "") or ""
    text = str(exc)
    return code in ("PERMISSION_DENIED", "UNAUTHENTICATED") or any(
        k in text for k in ("401", "403", "Unauthorized", "Forbidden", "PERMISSION_DENIED"))
