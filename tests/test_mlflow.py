"""MLflow, against real tracking stores (a local SQLite store, and a real `mlflow server`
on 127.0.0.1): what MLflow stores equals results.json, the registry's model version
gets the verdict, and a store that fails never costs the audit."""

from __future__ import annotations

import contextlib
import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from audit.cli import main
from tests.conftest import FAST, make_folder

mlflow = pytest.importorskip("mlflow")

NAME = "waste-classifier"


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path, monkeypatch):
    """A SQLite store keeps run artifacts under ./mlruns: in the test's folder, not the
    checkout."""
    monkeypatch.chdir(tmp_path)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return make_folder(tmp_path_factory.mktemp("mlflow") / "data", per_class=10, seed=4)


def _store(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'mlflow.db'}"


def register(uri: str, model: Path) -> str:
    """Log ``model`` and its sidecar as a training run's artifacts and register them, as a
    training job would; the new version."""
    from mlflow import MlflowClient

    client = MlflowClient(uri, uri)
    found = client.get_experiment_by_name("training")
    run = client.create_run(found.experiment_id if found else client.create_experiment(
        "training"))
    folder = model.parent / f"register-{run.info.run_id[:8]}"
    folder.mkdir()
    for p in (model, Path(str(model) + ".json")):
        shutil.copy(p, folder / p.name)
    client.log_artifacts(run.info.run_id, str(folder), "model")
    client.set_terminated(run.info.run_id)
    if not client.search_registered_models(f"name = '{NAME}'"):
        client.create_registered_model(NAME)
    return str(client.create_model_version(NAME, f"runs:/{run.info.run_id}/model",
                                           run.info.run_id).version)


def assert_run_equals_results(uri: str, out: Path) -> dict:
    from mlflow import MlflowClient

    from audit.core.paths import metric_values
    from reports.tracking import metric_key

    results = json.loads((out / "results.json").read_text())
    client = MlflowClient(uri, uri)
    run = client.get_run(results["mlflow"]["run_id"])
    values = metric_values(results)
    assert len(values) > 100
    assert run.data.metrics == {metric_key(p): v for p, v in values.items()}
    assert run.data.params["model_sha256"] == results["model"]["sha256"]
    assert run.data.params["data_fingerprint"] == results["data"]["eval"]["fingerprint"]
    assert run.data.tags["waste_audit.verdict"] == results["gate"]["status"]
    assert run.info.status == "FINISHED"
    logged = {a.path for a in client.list_artifacts(run.info.run_id)}
    assert {"results.json", "items.parquet", "metric_keys.json"} <= logged
    with open(client.download_artifacts(run.info.run_id, "results.json", str(out.parent)),
              "rb") as fh:
        assert fh.read() == (out / "results.json").read_bytes()
    return results


def test_a_registered_version_is_audited_logged_and_tagged(tmp_path, tiny_model_file, data):
    uri = _store(tmp_path)
    register(uri, tiny_model_file)
    version = register(uri, tiny_model_file)  # two versions: "latest" is the second
    cfg = tmp_path / "audit.toml"
    cfg.write_text('[mlflow]\nexperiment = "nightly"\nrun_name = "re-audit"\n')
    out = tmp_path / "out"
    assert main(["run", "--config", str(cfg), "--model", f"models:/{NAME}/latest",
                 "--mlflow", uri, "--data", str(data), "--out", str(out), *FAST]) == 0
    results = assert_run_equals_results(uri, out)
    assert results["model"]["registry"]["version"] == version
    assert results["mlflow"]["experiment"] == "nightly"
    from mlflow import MlflowClient

    client = MlflowClient(uri, uri)
    assert client.get_run(results["mlflow"]["run_id"]).info.run_name == "re-audit"
    tags = client.get_model_version(NAME, version).tags
    assert tags["waste_audit.verdict"] == results["gate"]["status"]
    assert tags["waste_audit.run_id"] == results["mlflow"]["run_id"]
    assert tags["waste_audit.model_sha256"] == results["model"]["sha256"]
    # An alias resolves to its version; the first version stays untagged.
    client.set_registered_model_alias(NAME, "champion", "1")
    assert main(["run", "--model", f"models:/{NAME}@champion", "--data", str(data),
                 "--out", str(tmp_path / "alias"), "--mlflow", uri, *FAST]) == 0
    again = json.loads((tmp_path / "alias" / "results.json").read_text())
    assert again["model"]["registry"]["version"] == "1"
    assert client.get_model_version(NAME, "1").tags["waste_audit.run_id"] == \
        again["mlflow"]["run_id"]
    # Its artifacts lie beside the SQLite database, wherever the audit ran from; without
    # [mlflow] run_name a run is named by what was audited on what, and when.
    run = client.get_run(again["mlflow"]["run_id"])
    assert run.info.artifact_uri.startswith((tmp_path / "mlartifacts").as_uri())
    from reports.tracking import run_name

    assert run_name(str(tiny_model_file), str(data)).startswith(
        f"{tiny_model_file.name} on {data.name} 20")


def test_a_file_store_is_refused_with_the_database_spelling(tmp_path, data, capsys,
                                                            tiny_model_file, no_model_load):
    """MLflow 3 writes no file stores: said as such, with what to use, before any work."""
    uri = (tmp_path / "mlruns").as_uri()
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(tmp_path / "out"), "--mlflow", uri, *FAST]) == 2
    err = capsys.readouterr().err
    assert "no longer writes to a file store" in err and "sqlite:///" in err
    assert "MLFLOW_ALLOW_FILE_STORE=true" in err and err.count("\n") == 1


@pytest.mark.parametrize("uri, expected", [
    ("models:/no-such-model/1", "not found"),
    (f"models:/{NAME}/99", "not found"),
    (f"models:/{NAME}@nobody", "nobody"),
    (f"models:/{NAME}/one", "is not a number"),
    ("models:/", "not a registry URI"),
])
def test_a_model_version_that_does_not_exist_is_exit_2_before_the_audit(
        tmp_path, tiny_model_file, data, capsys, uri, expected):
    store = _store(tmp_path)
    register(store, tiny_model_file)
    cfg = tmp_path / "audit.toml"
    cfg.write_text(f'[mlflow]\ntracking_uri = "{store}"\n')
    out = tmp_path / "out"
    assert main(["run", "--config", str(cfg), "--model", uri, "--data", str(data),
                 "--out", str(out), *FAST]) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_tracking_server_is_exit_2_before_any_work(tmp_path, data, capsys,
                                                                   tiny_model_file,
                                                                   no_model_load):
    uri = f"http://127.0.0.1:{_free_port()}"
    out = tmp_path / "out"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(out), "--mlflow", uri, *FAST]) == 2
    err = capsys.readouterr().err
    assert f"MLflow at {uri} cannot be reached" in err and "Traceback" not in err
    assert not out.exists()


def test_a_password_in_the_tracking_uri_is_refused(tmp_path, data, capsys, tiny_model_file):
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(tmp_path / "out"), "--mlflow", "http://bob:hunter2@127.0.0.1:1",
                 *FAST]) == 2
    err = capsys.readouterr().err
    assert "holds a password" in err and "hunter2" not in err


def test_logging_that_fails_after_the_audit_keeps_it_and_exits_4(tmp_path, data, capsys,
                                                                 tiny_model_file):
    """The experiment's artifact root is a file: the run is created, the audit runs, and
    storing its artifacts fails. The audit stays on disk, the failure is named, exit 4;
    `audit log` logs it later into the same run."""
    from mlflow import MlflowClient

    from audit import status_codes

    uri = _store(tmp_path)
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("x")
    MlflowClient(uri, uri).create_experiment("waste-audit", artifact_location=str(blocker))
    out = tmp_path / "out"
    code = main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(out), "--mlflow", uri, *FAST])
    assert code == status_codes.TRACKING_FAILED == 4
    err = capsys.readouterr().err
    assert "logging the audit to run" in err and f"the audit is kept in {out}" in err
    results = json.loads((out / "results.json").read_text())
    client = MlflowClient(uri, uri)
    run = client.get_run(results["mlflow"]["run_id"])
    assert run.info.status == "FAILED" and "failed" in run.data.tags["waste_audit.status"]
    # Fixed store: the kept audit is logged into the run its results.json names.
    blocker.unlink()
    blocker.mkdir()
    assert main(["log", str(out)]) == 0
    assert_run_equals_results(uri, out)


@contextlib.contextmanager
def mlflow_server(tmp_path: Path, *extra: str, env: dict | None = None):
    """A real ``mlflow server`` on 127.0.0.1 (its URI), stopped afterwards; the test is
    skipped when the installed MLflow cannot start one."""
    import os
    import urllib.request

    port = _free_port()
    uri = f"http://127.0.0.1:{port}"
    server = subprocess.Popen(
        [sys.executable, "-m", "mlflow", "server", "--host", "127.0.0.1", "--port", str(port),
         "--backend-store-uri", _store(tmp_path), "--artifacts-destination",
         str(tmp_path / "artifacts"), "--workers", "1", *extra],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path,
        env={**os.environ, **(env or {})})
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                with urllib.request.urlopen(f"{uri}/health", timeout=2) as r:
                    if r.status == 200:
                        break
            except OSError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                pytest.skip(f"mlflow server did not start: {server.stderr.read()[-300:]!r}")
            time.sleep(0.5)
        yield uri
    finally:
        server.terminate()
        server.wait(30)


def test_a_real_mlflow_server_on_localhost(tmp_path, data, tiny_model_file, capsys,
                                           monkeypatch):
    """A real `mlflow server` with MLflow's basic-auth app (`mlflow[auth]`; without it, a
    plain server): with an account, the registered version is audited, logged and tagged;
    with a wrong password, exit 2 before any work, the password never shown."""
    import importlib.util

    extra, env = [], {}
    auth = importlib.util.find_spec("flask_wtf") is not None
    if auth:
        ini = tmp_path / "auth.ini"
        ini.write_text("[mlflow]\ndefault_permission = READ\n"
                       f"database_uri = sqlite:///{tmp_path / 'auth.db'}\n"
                       "admin_username = admin\nadmin_password = a-long-test-only-Passw0rd\n"
                       "authorization_function = "
                       "mlflow.server.auth:authenticate_request_basic_auth\n")
        extra = ["--app-name", "basic-auth"]
        env = {"MLFLOW_AUTH_CONFIG_PATH": str(ini),
               "MLFLOW_FLASK_SERVER_SECRET_KEY": "test-only-secret"}
        monkeypatch.setenv("MLFLOW_TRACKING_USERNAME", "admin")
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "a-long-test-only-Passw0rd")
    with mlflow_server(tmp_path, *extra, env=env) as uri:
        version = register(uri, tiny_model_file)
        out = tmp_path / "out"
        assert main(["run", "--model", f"models:/{NAME}/{version}", "--mlflow", uri,
                     "--data", str(data), "--out", str(out), *FAST]) == 0
        results = assert_run_equals_results(uri, out)
        from mlflow import MlflowClient

        tags = MlflowClient(uri, uri).get_model_version(NAME, version).tags
        assert tags["waste_audit.verdict"] == results["gate"]["status"]
        if not auth:
            return
        capsys.readouterr()
        monkeypatch.setenv("MLFLOW_TRACKING_PASSWORD", "not-the-password")
        refused = tmp_path / "refused"
        assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                     str(refused), "--mlflow", uri, *FAST]) == 2
        err = capsys.readouterr().err
        assert f"MLflow at {uri} refused access" in err and "not-the-password" not in err
        assert len(err.strip().splitlines()) == 1 and not refused.exists()


def test_the_documented_scheduled_reaudit_runs(tmp_path, tiny_model_file, data):
    """retrain -> register -> `audit run --model models:/NAME/latest --mlflow --gate
    --baseline approved --archive DIR`: the first run has no approved audit to compare
    with and says so; the gate's verdict lands on the version either way."""
    uri = _store(tmp_path)
    version = register(uri, tiny_model_file)
    rules = tmp_path / "rules.toml"
    rules.write_text('[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = 0.0\n'
                     '[[rule]]\nmetric = "performance.accuracy"\nmax_drop = 0.05\n')
    out, archive = tmp_path / "out", tmp_path / "archive"
    assert main(["run", "--model", f"models:/{NAME}/latest", "--mlflow", uri, "--gate",
                 "--baseline", "approved", "--archive", str(archive), "--rules", str(rules),
                 "--data", str(data), "--out", str(out), *FAST]) == 0
    results = assert_run_equals_results(uri, out)
    assert results["gate"]["status"] == "pass" and results["gate"]["enforced"]
    from mlflow import MlflowClient

    tags = MlflowClient(uri, uri).get_model_version(NAME, version).tags
    assert tags["waste_audit.verdict"] == "pass" and tags["waste_audit.gate"] == "enforced"
    assert any(p.is_dir() and (p / "results.json").is_file() for p in archive.iterdir())


def test_fetches_of_one_version_share_an_immutable_cache_folder(tmp_path, tiny_model_file):
    """Two audits of one version (one after the other, or at once) use one folder named by
    the model's sha256; a damaged cached copy is replaced, never used."""
    from audit.core.provenance import sha256_file
    from model.registry import fetch_registered

    uri = _store(tmp_path)
    version = register(uri, tiny_model_file)
    first, record = fetch_registered(f"models:/{NAME}/{version}", uri)
    again, _ = fetch_registered(f"models:/{NAME}/{version}", uri)
    assert first == again and sha256_file(first) == sha256_file(tiny_model_file)
    assert record["version"] == version and record["source"].startswith("runs:/")
    assert first.parent.parent.name == f"{NAME}-v{version}-" \
        f"{sha256_file(tiny_model_file)[:16]}"
    assert not [p for p in first.parent.parent.parent.iterdir() if p.name.startswith(".")]
    first.write_bytes(b"damaged")
    fixed, _ = fetch_registered(f"models:/{NAME}/{version}", uri)
    assert sha256_file(fixed) == sha256_file(tiny_model_file)


def test_concurrent_audits_can_create_one_sqlite_store(tmp_path):
    """Three audits opening a new SQLite store at once: MLflow alone leaves it broken for
    good ("_alembic_tmp_latest_metrics already exists"); under the store's lock file each
    gets its run."""
    uri = _store(tmp_path)
    code = ("from audit.config import MlflowSettings\n"
            "from reports.tracking import start_run\n"
            f"print(start_run(MlflowSettings(tracking_uri={uri!r}), 'm')['run_id'])\n")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, cwd=Path(__file__).parents[1])
             for _ in range(3)]
    outs = [p.communicate(timeout=180) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e[-500:] for _, e in outs]
    from mlflow import MlflowClient

    ids = {o.strip() for o, _ in outs}
    assert len(ids) == 3 and all(MlflowClient(uri, uri).get_run(i) for i in ids)
