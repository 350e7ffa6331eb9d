"""Shared fixtures: small synthetic image folders and tiny models."""

from __future__ import annotations

import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
# Converted LiteRT flatbuffers of test models go to a private cache, not the user's.
os.environ.setdefault("WASTE_AUDIT_CACHE", tempfile.mkdtemp(prefix="waste-audit-test-cache-"))
# The re-audit cache's key lives outside every cache folder: a private one per test process.
os.environ.setdefault("WASTE_AUDIT_CACHE_KEY", os.path.join(
    tempfile.mkdtemp(prefix="waste-audit-test-key-"), "cache.key"))

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("WASTE_AUDIT_SHARED", ROOT.parent / "shared"))
TRASHNET = SHARED / "data" / "trashnet"
KERAS_CACHE = SHARED / "keras"

if KERAS_CACHE.is_dir():
    os.environ.setdefault("KERAS_HOME", str(KERAS_CACHE))

needs_shared = pytest.mark.skipif(
    not (TRASHNET.is_dir() and KERAS_CACHE.is_dir()),
    reason=f"../shared (TrashNet images and Keras weights) not found at {SHARED}",
)

CLASSES = ("glass", "metal", "paper")

#: The flags of a test audit that needs neither the arm replay nor the report (one list for
#: every test file; a test that reads the report drops ``--no-report``).
FAST = ("--quiet", "--no-sim", "--no-report")
#: A test audit that renders its report.
WITH_REPORT = ("--quiet", "--no-sim")


def audit_with_config(tmp: Path, name: str, toml: str, model, data, *extra: str) -> Path:
    """``audit run`` (no sim, no report) with a config file holding ``toml``, into
    ``tmp / name``; asserts exit 0 and returns the output folder."""
    from audit.cli import main

    cfg = tmp / f"{name}.toml"
    cfg.write_text(toml)
    out = tmp / name
    assert main(["run", "--config", str(cfg), "--model", str(model), "--data", str(data),
                 "--out", str(out), "--quiet", "--no-sim", "--no-report", *extra]) == 0
    return out


def load_with_items(folder: Path) -> dict:
    """A results.json with its item table attached as ``items`` / ``ood_items`` records."""
    from audit.core.itemtable import attach_items
    from audit.core.results import load_results

    return attach_items(load_results(folder), folder if folder.is_dir() else folder.parent)


def write_image(path: Path, colour: tuple[int, int, int], size=(40, 30), seed=0, fmt=None):
    """A noisy solid-colour image: classes are separable by colour."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    arr = np.clip(np.array(colour)[None, None, :] + rng.normal(0, 12, (size[1], size[0], 3)),
                  0, 255).astype(np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(arr).save(path, format=fmt)
    return path


COLOURS = {"glass": (40, 160, 60), "metal": (150, 150, 160), "paper": (230, 220, 200),
           "plastic": (40, 60, 200), "cardboard": (160, 110, 60), "trash": (90, 40, 90)}


def make_folder(root: Path, classes=CLASSES, per_class=8, seed=0) -> Path:
    for k, c in enumerate(classes):
        for i in range(per_class):
            ext = ".png" if i % 3 == 0 else ".jpg"
            write_image(root / c / f"{c}_{i}{ext}", COLOURS[c], seed=seed * 1000 + k * 100 + i)
    return root


@pytest.fixture
def no_model_load(monkeypatch):
    """A bad input must be refused before the model is loaded (before TensorFlow works):
    loading it fails the test. This replaces wall-clock limits, which flake under load;
    the times themselves are measured by ``bench/bench_fail_fast.py``."""
    import model.store

    def refuse(path, *args, **kwargs):
        raise AssertionError(f"the model {path} was loaded before the bad input was refused")

    monkeypatch.setattr(model.store, "load_classifier", refuse)


#: Runs ``audit`` in a child process and writes ``TF=1`` to stderr when TensorFlow was
#: imported by the time it ended: a refusal "before TensorFlow starts" says ``TF=0``.
AUDIT_TF_PROBE = ("import sys; from audit.cli import main; rc = main(sys.argv[1:]); "
                  "sys.stderr.write('TF=%d\\n' % ('tensorflow' in sys.modules)); sys.exit(rc)")


@pytest.fixture
def image_folder(tmp_path: Path) -> Path:
    return make_folder(tmp_path / "data")


def make_key(folder: Path, name: str, passphrase: str | None = None) -> tuple[Path, str]:
    """A fresh OpenSSH ed25519 private key file, and its allowed_signers line."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    key = Ed25519PrivateKey.generate()
    crypt = serialization.BestAvailableEncryption(passphrase.encode()) if passphrase \
        else serialization.NoEncryption()
    path = folder / name
    folder.mkdir(parents=True, exist_ok=True)
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                       serialization.PrivateFormat.OpenSSH, crypt))
    public = key.public_key().public_bytes(serialization.Encoding.OpenSSH,
                                           serialization.PublicFormat.OpenSSH).decode()
    return path, f"{name}@example.org {public}"


TEST_RECIPE_CHANGES = dict(image_size=32, epochs=3, augment_views=1)


def tiny_recipe():
    """The ``tiny`` recipe shrunk to 32 px and 3 epochs, for fast tests."""
    from model.recipes import get_recipe

    return get_recipe("tiny").with_overrides(**TEST_RECIPE_CHANGES)


#: Test modules by measured time, longest first (docs/benchmarks.md, "The test suite"). With
#: ``-n 2 --dist loadscope`` pytest-xdist hands out whole modules in collection order, one
#: more to a worker each time it runs low: the longest starting first keeps the two workers
#: finishing together (longest-processing-time-first). Unlisted modules follow, in name
#: order; the order of tests within a module never changes.
LONGEST_FIRST = ("test_model", "test_mlflow", "test_beam", "test_audit_run", "test_engines",
                 "test_hostile", "test_bad_input", "test_sim", "test_reports",
                 "test_conformance", "test_leakage", "test_new_user", "test_integration",
                 "test_cache", "test_backbones", "test_drift", "test_streaming", "test_fuzz",
                 "test_examples", "test_archive", "test_onnx")


def pytest_collection_modifyitems(config, items):
    rank = {name: k for k, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.stem, len(rank)))  # stable


def _shared_root(tmp_path_factory) -> Path:
    """A folder every pytest-xdist worker of this run sees (the parent of the workers'
    base temps), or this session's base temp when the run has no workers."""
    base = tmp_path_factory.getbasetemp()
    root = (base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base) / "built-once"
    root.mkdir(exist_ok=True)
    return root


def built_once(tmp_path_factory, name: str, build) -> Path:
    """``build(folder)`` run once per test run, by whichever worker asks first; the others
    wait on a lock and get the same folder. Marked done only when ``build`` returned, so a
    build that failed is tried again (and fails again, visibly) rather than half-read."""
    from filelock import FileLock

    root = _shared_root(tmp_path_factory)
    folder, done = root / name, root / f"{name}.done"
    with FileLock(str(root / f"{name}.lock")):
        if not done.exists():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.write_text("built\n")
    return folder


def _train_tiny(folder: Path) -> None:
    from model.training import train_and_save

    data = make_folder(folder / "data", per_class=10)
    train_and_save(data, tiny_recipe(), folder / "tiny.keras", seed=0, weights="none")


@pytest.fixture
def private_cache(tmp_path, monkeypatch) -> Path:
    """A LiteRT cache of this test's own: for a test that damages cache files, which
    the session's shared cache would hand to tests running beside it."""
    monkeypatch.setenv("WASTE_AUDIT_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="session")
def tiny_model_file(tmp_path_factory) -> Path:
    """A tiny trained classifier (random backbone, 32 px) saved with its sidecar, beside
    the folder it was trained on (``data/``); trained once per test run."""
    return built_once(tmp_path_factory, "tiny", _train_tiny) / "tiny.keras"


@dataclass(frozen=True)
class AuditSpec:
    """One test audit: ``audit run`` of ``model`` on a synthetic folder (``make_folder``
    with ``classes``, ``per_class``, ``seed``), optionally a config file holding ``toml``
    and extra flags. The key of the shared audits."""

    per_class: int = 6
    seed: int = 3
    classes: tuple[str, ...] = CLASSES
    toml: str = ""
    flags: tuple[str, ...] = WITH_REPORT

    def key(self) -> str:
        import hashlib

        return "audit-" + hashlib.sha256(repr(self).encode()).hexdigest()[:16]


def _file_hashes(folder: Path) -> dict[str, str]:
    import hashlib

    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def shared_audit(tmp_path_factory, tiny_model_file):
    """``shared_audit(AuditSpec(...))`` -> the output folder of that audit of the tiny
    model, built once per test run and handed to every test that asks (with its data in
    ``folder.parent / "data"``). Read-only: a test that changes an output copies it first;
    the session's end checks that no file of a shared audit changed."""
    from audit.cli import main

    handed: dict[Path, dict[str, str]] = {}

    def get(spec: AuditSpec = AuditSpec()) -> Path:
        def build(folder: Path) -> None:
            data = make_folder(folder / "data", classes=spec.classes,
                               per_class=spec.per_class, seed=spec.seed)
            extra = []
            if spec.toml:
                (folder / "audit.toml").write_text(spec.toml)
                extra = ["--config", str(folder / "audit.toml")]
            assert main(["run", *extra, "--model", str(tiny_model_file), "--data", str(data),
                         "--out", str(folder / "out"), *spec.flags]) == 0

        out = built_once(tmp_path_factory, spec.key(), build) / "out"
        handed.setdefault(out, _file_hashes(out))
        return out

    yield get
    changed = [str(out) for out, hashes in handed.items() if _file_hashes(out) != hashes]
    assert not changed, f"a test changed a shared audit (copy it first): {changed}"


# Property-based tests: a short run by default; `pytest --hypothesis-profile=long` runs more.
try:
    from hypothesis import HealthCheck, settings

    _quiet = [HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
              HealthCheck.data_too_large]
    settings.register_profile("ci", max_examples=25, deadline=None,
                              suppress_health_check=_quiet, derandomize=True)
    settings.register_profile("long", max_examples=600, deadline=None,
                              suppress_health_check=_quiet)
    settings.load_profile("ci")
except ModuleNotFoundError:  # hypothesis is a dev dependency; its tests skip without it
    pass


def audit_until_staged(model: Path, data: Path, out: Path, *extra: str):
    """Start ``audit run`` in a child process and return it (a Popen) once its staging
    folder beside ``out`` exists (or it has ended): the moment to interrupt it.

    SIGINT is back to its default in the child: a test run started in the background
    (nohup, &) ignores it, and a child would inherit that."""
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "audit", "run", "--model", str(model), "--data", str(data),
         "--out", str(out), "--quiet", "--no-sim", *extra], cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 240
    while not list(out.parent.glob(f".{out.name}.waste-audit-tmp-*")) and proc.poll() is None \
            and time.monotonic() < deadline:
        time.sleep(0.005)
    return proc


def follow_user_paths(out: Path, section: str, needle: str, tmp: Path,
                      archive: Path | None = None) -> None:
    """The paths a user takes after ``audit run`` rendered ``out``: the report holds
    ``section`` saying ``needle``; ``audit report`` renders it again from results.json
    alone (into ``tmp``); ``audit compare`` reads it (against itself: nothing regresses);
    the archive it was added to by ``audit run --archive`` (``archive``, default
    ``tmp / "archive"``) verifies and shows it."""
    from bs4 import BeautifulSoup

    from audit.cli import main

    def section_text(html: Path) -> str:
        node = BeautifulSoup(html.read_text(encoding="utf-8"), "html.parser").find(
            id=section)
        assert node is not None, f"no section {section!r} in {html}"
        return " ".join(node.get_text(" ").split())

    assert needle in section_text(out / "report.html")
    again = tmp / f"{out.name}-again.html"
    assert main(["report", str(out / "results.json"), "--out", str(again)]) == 0
    assert needle in section_text(again)
    assert main(["compare", str(out / "results.json"), str(out / "results.json"), "--html",
                 str(tmp / f"{out.name}-compare.html")]) == 0
    arch = archive or tmp / "archive"
    assert main(["archive", "verify", str(arch)]) == 0
    assert main(["archive", "show", str(arch), "latest"]) == 0
