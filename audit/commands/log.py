"""``audit log``: log a finished audit folder to MLflow (again), from its results.json."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", help="an audit's output folder (or its results.json)")
    p.add_argument("--mlflow", nargs="?", const=True, metavar="TRACKING_URI",
                   help="tracking URI (default: the run results.json names, else "
                   "$MLFLOW_TRACKING_URI)")
    p.add_argument("--experiment", default="waste-audit",
                   help="experiment of a new run (default: waste-audit)")


def run(args: argparse.Namespace) -> int:
    """Into the run results.json names when it is in that store (so results.json's run id
    stays true), else into a new run; the registered version is tagged again."""
    from pathlib import Path

    from audit.config import MlflowSettings
    from audit.core.mlflow_client import connect
    from audit.core.results import load_results
    from reports.tracking import log_audit, start_run, tag_model_version

    path = Path(args.results)
    folder = path if path.is_dir() else path.parent
    results = load_results(path)
    recorded = results.get("mlflow") or {}
    uri = args.mlflow if isinstance(args.mlflow, str) else recorded.get("tracking_uri")
    handle = None
    if recorded and uri == recorded.get("tracking_uri"):
        client, _ = connect(uri, "audit log")
        try:
            client.get_run(recorded["run_id"])
            handle = recorded
        except Exception:  # deleted, or another store under the same URI: a new run
            handle = None
    if handle is None:
        handle = start_run(MlflowSettings(tracking_uri=uri, experiment=args.experiment),
                           results["model"]["file"], results["data"]["eval"].get("root"))
        if recorded:
            print(f"note: results.json names run {recorded['run_id']}, which is not in "
                  f"{handle['tracking_uri']}; logged as new run {handle['run_id']}")
    logged = log_audit(handle, folder, results)
    registry = results["model"].get("registry")
    if registry:
        tag_model_version(registry, results, handle["run_id"])
    print(f"mlflow: run {handle['run_id']} in experiment {handle['experiment']!r} at "
          f"{handle['tracking_uri']} ({logged['n_metrics']} metrics, {logged['n_artifacts']} "
          "artifacts)" + (f"; verdict tagged on {registry['name']} version "
                          f"{registry['version']}" if registry else ""))
    return 0
