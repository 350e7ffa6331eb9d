"""Models from an MLflow model registry: ``--model models:/NAME/VERSION``.

A registered version's artifacts are a folder holding one model file (``.keras``,
``.h5``, ``.tflite`` or ``.onnx``) and its sidecar ``<file>.json``, e.g. logged with
``mlflow.log_artifacts("model-dir", "model")`` and registered from
``runs:/<run id>/model``. ``models:/NAME/VERSION``, ``models:/NAME/latest`` (the
highest version) and ``models:/NAME@ALIAS`` are resolved to a concrete version first,
so the audit records (and, with ``--mlflow``, tags) exactly the version it audited.
"""

from __future__ import annotations

import re
import shutil
import tempfile
from pathlib import Path

from audit.core.errors import ModelError

_URI = re.compile(r"^models:/(?P<name>[^/@]+)(?:/(?P<version>[^/@]+)|@(?P<alias>[^/@]+))/?$")


def is_registry_uri(text: str | None) -> bool:
    return bool(text) and str(text).startswith("models:")


def parse_uri(uri: str) -> tuple[str, str | None, str | None]:
    """(name, version or "latest" or None, alias or None) of a ``models:/`` URI."""
    match = _URI.match(uri)
    if not match:
        raise ModelError(f"--model {uri} is not a registry URI of the form "
                         "models:/NAME/VERSION, models:/NAME/latest or models:/NAME@ALIAS",
                         "name the registered model and its version or alias")
    return match["name"], match["version"], match["alias"]


def _version(client, uri: str, name: str, version: str | None, alias: str | None):
    from mlflow.exceptions import MlflowException

    try:
        if alias:
            return client.get_model_version_by_alias(name, alias)
        if version == "latest":
            versions = client.search_model_versions(f"name = '{name}'")
            if not versions:
                raise ModelError(f"--model {uri}: registered model {name!r} has no versions",
                                 "register a version first")
            return max(versions, key=lambda v: int(v.version))
        if not version.isdigit():
            raise ModelError(f"--model {uri}: version {version!r} is not a number",
                             "use models:/NAME/3, models:/NAME/latest or models:/NAME@ALIAS")
        return client.get_model_version(name, version)
    except MlflowException as exc:
        from audit.core.mlflow_client import mlflow_reason

        raise ModelError(f"--model {uri}: {mlflow_reason(exc)}",
                         "check the name, version or alias in the MLflow registry") from None


def _settle(staging: Path, model: Path, final: Path) -> Path:
    """Move a fetched version into its content-addressed cache folder ``final`` (named by
    the model file's sha256, so it never changes once there) and return the model file in
    it. Another audit that fetched the same version first wins: its folder is used, once
    its file is checked, and this copy dropped."""
    from audit.core.provenance import sha256_file

    target = final / model.relative_to(staging)
    for _ in range(2):
        try:
            staging.rename(final)
            return target
        except OSError:  # already there (or being replaced): use it if it is intact
            if target.is_file() and sha256_file(target)[:16] == final.name.rsplit("-", 1)[1]:
                shutil.rmtree(staging, ignore_errors=True)
                return target
            shutil.rmtree(final, ignore_errors=True)  # damaged: replaced by this fetch
    raise ModelError(f"cannot store the fetched model in {final}",
                     "check the cache folder's permissions ($WASTE_AUDIT_CACHE)")


def fetch_registered(uri: str, tracking_uri: str | None) -> tuple[Path, dict]:
    """Download the model version ``uri`` names; (the local model file, its record for
    results.json: uri, name, version, source, run_id, tracking_uri).

    Raises
    ------
    ModelError
        A malformed URI, an unreachable registry, a version that does not exist, or
        artifacts that do not hold exactly one model file.
    """
    from audit.core.mlflow_client import connect, mlflow_reason
    from audit.core.provenance import sha256_file
    from model.engines import cache_dir
    from model.store import MODEL_SUFFIXES

    name, version, alias = parse_uri(uri)
    client, where = connect(tracking_uri, "--model " + uri)
    mv = _version(client, uri, name, version, alias)
    import mlflow
    from mlflow.exceptions import MlflowException

    root = cache_dir().parent / "registry"
    root.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".fetch-", dir=root))
    try:
        source = client.get_model_version_download_uri(name, mv.version)
        local = Path(mlflow.artifacts.download_artifacts(
            artifact_uri=source, dst_path=str(staging), tracking_uri=where))
    except (MlflowException, OSError) as exc:
        shutil.rmtree(staging, ignore_errors=True)
        raise ModelError(f"--model {uri}: its artifacts cannot be downloaded "
                         f"({mlflow_reason(exc)})", "check the version's source") from None
    files = sorted(p for p in ([local] if local.is_file() else local.rglob("*"))
                   if p.is_file() and p.suffix in MODEL_SUFFIXES)
    if len(files) != 1:
        shutil.rmtree(staging, ignore_errors=True)
        found = ", ".join(p.name for p in files[:5]) or "none"
        raise ModelError(f"--model {uri}: version {mv.version}'s artifacts hold "
                         f"{len(files)} model files ({found}), not one",
                         "register a folder with one model file and its sidecar <file>.json")
    model_file = _settle(staging, files[0], root / (
        f"{re.sub(r'[^A-Za-z0-9_.-]', '_', name)}-v{mv.version}-"
        f"{sha256_file(files[0])[:16]}"))
    return model_file, {"uri": uri, "name": name, "version": str(mv.version),
                        "alias": alias, "source": source, "run_id": mv.run_id or None,
                        "tracking_uri": where}
