"""MLflow: each audit as one MLflow run, and its verdict on the registered model version.

The run is created before the audit starts (so a tracking store that cannot be reached,
or refuses us, stops the audit before any work, and the run id goes into results.json),
and filled from the published output folder afterwards, reading results.json only:

- params: model sha256 and file, data fingerprint, seed, config sha256, tool and schema
  version, forward engine;
- metrics: every catalogue metric results.json holds (:func:`audit.core.paths.metric_values`),
  keyed by its gate path (``per_class.glass.recall``, the name a rule uses). Units: the run
  description lists each unit's metric patterns, and the artifact ``metric_keys.json``
  gives every key's path, label, unit and direction;
- tags: ``waste_audit.verdict`` (the gate's pass/warn/fail), ``waste_audit.gate``
  (enforced or not), schema version, flags, the model's sha256;
- artifacts: results.json, items.parquet (or the items/ folder of a sharded table),
  report.html with its assets, the attestation.

With ``--model models:/NAME/VERSION`` the same verdict tags are written to that model
version, for a promotion step to read.
"""

from __future__ import annotations

import json
import re
import tempfile
import time
from pathlib import Path

from audit.core.itemtable import DATASET_DIR
from audit.core.mlflow_client import TrackingError, connect, mlflow_reason, refused

#: Files of an output folder logged as artifacts (those present).
ARTIFACTS = ("results.json", "items.parquet", "report.html", "attestation.intoto.json")
TAG_PREFIX = "waste_audit."
_KEY_CHARS = re.compile(r"[^A-Za-z0-9_\-. :/]")
_MAX_KEY = 250  # MLflow's limit on a metric key
_MAX_TAG = 5000  # the tracking stores' shortest limit on a tag value
_BATCH = 1000  # metrics per log_batch call (MLflow's limit)


def artifact_location(uri: str) -> str | None:
    """Where a new experiment of a SQLite store keeps its artifacts: beside the database
    file, not in ./mlruns of whatever folder the first audit ran in (MLflow's default)."""
    if not uri.startswith("sqlite:///"):
        return None  # a server or another database: its own artifact root
    return (Path(uri[len("sqlite:///"):]).resolve().parent / "mlartifacts").as_uri()


def run_name(model_file: str, data: str | None) -> str:
    """The default name of an audit's run: what was audited on what, and when (UTC), so
    runs of one model are told apart in the MLflow UI."""
    import time

    on = f" on {Path(data).name}" if data else ""
    return f"{Path(model_file).name}{on} {time.strftime('%Y-%m-%d %H:%M', time.gmtime())}"


def start_run(settings, model_file: str, data: str | None = None) -> dict:
    """Create the run of the audit about to start: its record for results.json
    (tracking_uri, experiment, experiment_id, run_id).

    Raises
    ------
    TrackingError
        The store cannot be reached, or the experiment or run cannot be created.
    """
    client, uri = connect(settings.tracking_uri, "--mlflow")
    name = settings.experiment
    try:
        found = client.get_experiment_by_name(name)
        if found is not None and found.lifecycle_stage != "active":
            raise TrackingError(f"--mlflow: MLflow experiment {name!r} at {uri} is deleted",
                                "restore it, or set [mlflow] experiment to another name")
        experiment_id = found.experiment_id if found else client.create_experiment(
            name, artifact_location=artifact_location(uri))
        run = client.create_run(experiment_id, run_name=settings.run_name
                                or run_name(model_file, data),
                                tags={TAG_PREFIX + "status": "running"})
    except TrackingError:
        raise
    except Exception as exc:  # MLflow, requests and SQLAlchemy raise many types
        what = "refused to create" if refused(exc) else "cannot create"
        raise TrackingError(f"--mlflow: MLflow at {uri} {what} a run in experiment {name!r} "
                            f"({mlflow_reason(exc)})",
                            "check your permissions on the tracking store") from None
    return {"tracking_uri": uri, "experiment": name, "experiment_id": str(experiment_id),
            "run_id": run.info.run_id}


def end_failed(handle: dict, reason: str) -> None:
    """Mark the run of an audit that did not finish as FAILED, with the reason (best
    effort: the audit's own error is what the user must see)."""
    try:
        client, _ = connect(handle["tracking_uri"], "--mlflow")
        client.set_tag(handle["run_id"], TAG_PREFIX + "status", "failed")
        client.set_tag(handle["run_id"], TAG_PREFIX + "error", reason[:_MAX_TAG])
        client.set_terminated(handle["run_id"], "FAILED")
    except Exception:  # noqa: S110 - nothing more can be done about a store that is gone
        pass


def metric_key(path: str) -> str:
    """A metric path as an MLflow key: itself when MLflow accepts it (letters, digits,
    ``_-. :/``), else with each other character replaced by ``_`` and a short hash."""
    key = _KEY_CHARS.sub("_", path)
    if key != path or len(key) > _MAX_KEY:
        import hashlib

        key = f"{key[:_MAX_KEY - 9]}~{hashlib.sha256(path.encode()).hexdigest()[:8]}"
    return key


def verdict_tags(results: dict) -> dict[str, str]:
    """The tags an audit's run and its model version carry (from results.json)."""
    gate = results.get("gate") or {}
    flags = sorted({f.get("code", "") for f in results.get("flags") or []})
    return {
        TAG_PREFIX + "verdict": str(gate.get("status")),
        TAG_PREFIX + "gate": "enforced" if gate.get("enforced") else "not enforced",
        TAG_PREFIX + "fail_reasons": "; ".join(gate.get("fail_reasons") or [])[:_MAX_TAG],
        TAG_PREFIX + "schema_version": str(results.get("schema_version")),
        TAG_PREFIX + "flags": ",".join(flags)[:_MAX_TAG],
        TAG_PREFIX + "model_sha256": results["model"]["sha256"],
        TAG_PREFIX + "audited_at": str(results.get("created_at")),
    }


def _params(results: dict) -> dict[str, str]:
    from reports.attestation import config_sha256

    tool = results.get("tool") or {}
    engine = results["model"].get("engine") or {}
    return {
        "model_sha256": results["model"]["sha256"], "model_file": results["model"]["file"],
        "data_fingerprint": results["data"]["eval"]["fingerprint"],
        "seed": str(results.get("seed")),
        "config_sha256": config_sha256(results.get("config") or {}),
        "tool_version": str(tool.get("version") if isinstance(tool, dict) else tool),
        "schema_version": str(results.get("schema_version")),
        "engine": str(engine.get("name")),
        "n_eval_items": str(results["data"]["eval"].get("n_eval")),
    }


def _catalogue(values: dict[str, float]) -> tuple[list[dict], str]:
    """Each logged key's path, label, unit and direction; the run description: what the
    keys are and each unit's patterns (fractions are 0-1, not percentages)."""
    from audit.core.metrics import label_for, lookup

    rows, by_unit = [], {}
    for path in values:
        m = lookup(path)
        rows.append({"key": metric_key(path), "path": path, "label": label_for(path),
                     "unit": m.unit, "direction": m.direction, "pattern": m.pattern})
        by_unit.setdefault(m.unit, set()).add(m.pattern)
    lines = ["waste-audit results: each metric key is its results.json gate path (the name "
             "an `audit gate` rule uses). Units: `fraction` is 0-1 (not %); every key's "
             "label, unit and direction is in the artifact metric_keys.json.", ""]
    for unit in sorted(by_unit, key=lambda u: (u != "fraction", u)):
        patterns = sorted(by_unit[unit])
        shown = ", ".join(patterns) if unit != "fraction" else f"{len(patterns)} patterns"
        lines.append(f"- {unit}: {shown}")
    text = "\n".join(lines)
    return rows, text if len(text) <= _MAX_TAG else text[:_MAX_TAG - 40] + \
        "\n... (see metric_keys.json)"


def log_audit(handle: dict, out_dir: Path, results: dict) -> dict:
    """Fill the run from a published audit folder and end it FINISHED; what was logged
    (n_metrics, n_artifacts, seconds).

    Raises
    ------
    TrackingError
        Anything the store refused; the run is then ended FAILED (best effort).
    """
    from mlflow.entities import Metric, Param, RunTag

    from audit.core.paths import metric_values

    t0 = time.perf_counter()
    run_id = handle["run_id"]
    try:
        client, _ = connect(handle["tracking_uri"], "--mlflow")
        values = metric_values(results)
        stamp = int(time.time() * 1000)
        metrics = [Metric(metric_key(p), v, stamp, 0) for p, v in values.items()]
        rows, description = _catalogue(values)
        tags = {**verdict_tags(results), "mlflow.note.content": description,
                TAG_PREFIX + "status": "finished"}
        client.log_batch(run_id, params=[Param(k, v) for k, v in _params(results).items()],
                         tags=[RunTag(k, v) for k, v in tags.items()])
        for i in range(0, len(metrics), _BATCH):
            client.log_batch(run_id, metrics=metrics[i : i + _BATCH])
        logged = [name for name in ARTIFACTS if (out_dir / name).is_file()]
        for name in logged:
            client.log_artifact(run_id, str(out_dir / name))
        if (out_dir / DATASET_DIR).is_dir():  # a sharded item table
            client.log_artifacts(run_id, str(out_dir / DATASET_DIR), DATASET_DIR)
        if (out_dir / "assets").is_dir():
            client.log_artifacts(run_id, str(out_dir / "assets"), "assets")
        with tempfile.TemporaryDirectory() as tmp:
            keys = Path(tmp) / "metric_keys.json"
            keys.write_text(json.dumps(rows, indent=1), encoding="utf-8")
            client.log_artifact(run_id, str(keys))
        client.set_terminated(run_id, "FINISHED")
    except Exception as exc:  # MLflow, requests, SQLAlchemy and the filesystem
        reason = mlflow_reason(exc)
        end_failed(handle, f"logging the finished audit failed: {reason}")
        raise TrackingError(f"--mlflow: logging the audit to run {run_id} at "
                            f"{handle['tracking_uri']} failed ({reason})",
                            f"the audit is kept in {out_dir}; log it again with "
                            f"`audit log {out_dir} --mlflow`") from None
    return {"n_metrics": len(metrics), "n_artifacts": len(logged) + 1,
            "seconds": time.perf_counter() - t0}


def tag_model_version(registry: dict, results: dict, run_id: str | None) -> None:
    """The audit's verdict tags on the registered model version it audited."""
    client, _ = connect(registry["tracking_uri"], "--mlflow")
    tags = verdict_tags(results)
    if run_id:
        tags[TAG_PREFIX + "run_id"] = run_id
    try:
        for key, value in tags.items():
            client.set_model_version_tag(registry["name"], registry["version"], key, value)
    except Exception as exc:  # MLflow raises its own and requests' types
        raise TrackingError(f"--mlflow: cannot tag model version {registry['name']} "
                            f"{registry['version']} ({mlflow_reason(exc)})",
                            "check your permissions on the model registry") from None
