"""Every bad input is exit 2 with one line naming the file or value, before the work starts."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from audit import status_codes
from audit.cli import main
from tests.conftest import FAST, audit_until_staged, make_folder

ROOT = Path(__file__).resolve().parents[1]
needs_root_free = pytest.mark.skipif(os.geteuid() == 0, reason="root ignores file permissions")


def run_cli(*args: str) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    return rc, out.getvalue(), err.getvalue()


def one_line_error(rc: int, err: str, *needles: str) -> None:
    assert rc == status_codes.INPUT_ERROR, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("audit: error: "), err
    assert "Traceback" not in err and "internal error" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


def write_bomb(path: Path) -> Path:
    """A tiny PNG that declares 20 000 x 20 000 pixels (400 M > Pillow's 89 M limit)."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", 20000, 20000, 8, 2, 0, 0, 0)
    body = zlib.compress(b"\0" * 64)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", body)
                     + chunk(b"IEND", b""))
    return path


@pytest.fixture
def folder(tmp_path):
    return make_folder(tmp_path / "data", per_class=6, seed=7)


def test_decompression_bomb_is_a_bad_file(folder, tiny_model_file, tmp_path):
    write_bomb(folder / "glass" / "bomb.png")
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(tmp_path / "o"), *FAST)
    one_line_error(rc, err, "bomb.png", "decompression bomb")
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(tmp_path / "o"), "--skip-bad", *FAST)
    assert rc == 0, err
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert [b["path"] for b in res["data"]["eval"]["bad_files"]] == ["glass/bomb.png"]


def test_decompression_bomb_in_training_is_named(folder, tmp_path):
    write_bomb(folder / "glass" / "bomb.png")
    rc, _, err = run_cli("train", "--data", str(folder), "--recipe", "tiny", "--weights", "none",
                         "--epochs", "1", "--out", str(tmp_path / "m.keras"), "--quiet")
    one_line_error(rc, err, "bomb.png")


def test_dangling_and_looping_links_and_links_leaving_the_folder(folder, tiny_model_file,
                                                                 tmp_path):
    os.symlink(tmp_path / "nowhere.jpg", folder / "glass" / "dangling.jpg")
    os.symlink(folder / "metal" / "loop.jpg", folder / "metal" / "loop.jpg")
    outside = make_folder(tmp_path / "elsewhere", per_class=1, seed=8)
    os.symlink(outside / "paper" / "paper_0.png", folder / "paper" / "outside.png")
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(tmp_path / "o"), *FAST)
    one_line_error(rc, err)
    assert any(n in err for n in ("dangling.jpg", "loop.jpg", "outside.png"))
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(tmp_path / "o"), "--skip-bad", *FAST)
    assert rc == 0, err
    bad = {b["path"]: b["reason"] for b in json.loads(
        (tmp_path / "o" / "results.json").read_text())["data"]["eval"]["bad_files"]}
    assert "dangling" in bad["glass/dangling.jpg"]
    assert "cannot be resolved" in bad["metal/loop.jpg"]
    assert "outside the data folder" in bad["paper/outside.png"]
    cfg = tmp_path / "follow.toml"
    cfg.write_text("[data]\nfollow_symlinks = true\nskip_bad = true\n")
    rc, _, err = run_cli("run", "--config", str(cfg), "--model", str(tiny_model_file),
                         "--data", str(folder), "--out", str(tmp_path / "o2"), *FAST)
    assert rc == 0, err
    res = json.loads((tmp_path / "o2" / "results.json").read_text())
    assert res["data"]["eval"]["followed_links"][0]["path"] == "paper/outside.png"
    assert "paper/outside.png" not in {b["path"] for b in res["data"]["eval"]["bad_files"]}


@needs_root_free
def test_unreadable_file_is_a_bad_file(folder, tiny_model_file, tmp_path):
    target = folder / "glass" / "glass_1.jpg"
    target.chmod(0)
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(tmp_path / "o"), *FAST)
    one_line_error(rc, err, "glass_1.jpg", "permission")


def test_out_is_a_file_or_read_only_before_any_work(folder, tiny_model_file, tmp_path,
                                                    no_model_load):
    (tmp_path / "file").write_text("x")
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(tmp_path / "file"), *FAST)
    one_line_error(rc, err, "is a file")
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(tmp_path / "file" / "sub"), *FAST)
    one_line_error(rc, err)
    keep = tmp_path / "mine"
    keep.mkdir()
    (keep / "notes.txt").write_text("mine")
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(keep), *FAST)
    one_line_error(rc, err, "not an audit folder written by waste-audit")
    assert (keep / "notes.txt").read_text() == "mine"


# /sys refuses new entries even to root: a read-only place that works as root (CI) too.
READ_ONLY = Path("/sys/waste-audit-read-only")


@pytest.mark.skipif(not Path("/sys").is_dir(), reason="needs /sys (Linux)")
def test_read_only_out_archive_and_train_out(folder, tiny_model_file, tmp_path, no_model_load):
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(READ_ONLY / "o"), *FAST)
    one_line_error(rc, err, "not writable")
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(tmp_path / "o"), "--archive", str(READ_ONLY), *FAST)
    one_line_error(rc, err, "--archive")
    rc, _, err = run_cli("train", "--data", str(folder), "--out", str(READ_ONLY / "m.keras"))
    one_line_error(rc, err, "not writable")
    rc, _, err = run_cli("gate", str(tmp_path / "none.json"), "--junit",
                         str(READ_ONLY / "g.xml"))
    one_line_error(rc, err, "not writable")
    assert not (tmp_path / "o").exists()


def test_report_gate_compare_outputs_that_are_folders(tmp_path, hostile_results):
    (tmp_path / "folder").mkdir()
    rc, _, err = run_cli("report", str(hostile_results), "--out", str(tmp_path / "folder"))
    one_line_error(rc, err, "is a folder")
    rc, _, err = run_cli("gate", str(hostile_results), "--junit", str(tmp_path / "folder"))
    one_line_error(rc, err, "is a folder")
    rc, _, err = run_cli("compare", str(hostile_results), str(hostile_results), "--html",
                         str(tmp_path / "folder"))
    one_line_error(rc, err, "is a folder")


def test_model_with_a_dynamic_input_size(tmp_path, folder):
    import keras

    inp = keras.Input((None, None, 3))
    x = keras.layers.GlobalAveragePooling2D()(inp)
    out = keras.layers.Dense(3, activation="softmax")(x)
    keras.Model(inp, out).save(tmp_path / "dyn.keras")
    rc, _, err = run_cli("run", "--model", str(tmp_path / "dyn.keras"), "--data", str(folder),
                         "--out", str(tmp_path / "o"), *FAST)
    one_line_error(rc, err, "dyn.keras", "no fixed image size")


@pytest.mark.parametrize("text, needle", [
    ("rule = [1, 2]\n", "each rule must be a [[rule]] table"),
    ("rule = 5\n", "no [[rule]] tables"),
    ('[[rule]]\nmetric = 3\n', "needs metric"),
    ('[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = "high"\n',
     "value must be a number"),
])
def test_bad_rules_files(tmp_path, hostile_results, text, needle):
    rules = tmp_path / "r.toml"
    rules.write_text(text)
    rc, _, err = run_cli("gate", str(hostile_results), "--rules", str(rules))
    one_line_error(rc, err, needle)


@pytest.mark.parametrize("text, flag, needle", [
    ('seed = "abc"\n', [], "seed must be an integer"),
    ("", ["--seed", "-1"], "seed must be in"),
    ("[data]\ncalibration_fraction = 2\n", [], "calibration_fraction"),
    ("[fairness]\nbootstrap = -5\n", [], "fairness.bootstrap"),
    ("[sim]\nlayout = \"custom\"\n[sim.custom]\npick = [\"a\", 1]\n", [], "[sim.custom]"),
])
def test_bad_config_values_are_refused_in_under_a_second(tmp_path, folder, text, flag, needle,
                                                         no_model_load):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    rc, _, err = run_cli("run", "--config", str(cfg), "--data", str(folder), "--out",
                         str(tmp_path / "o"), *flag)
    one_line_error(rc, err, needle)


def test_deeply_nested_results(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    for cmd in (["gate", str(deep)], ["report", str(deep), "--out", str(tmp_path / "r.html")]):
        rc, _, err = run_cli(*cmd)
        one_line_error(rc, err, "deep.json")


def test_model_trained_on_a_tiny_folder_audited_on_it(tmp_path):
    from model.training import train_and_save
    from tests.conftest import tiny_recipe

    data = make_folder(tmp_path / "data", per_class=4)
    train_and_save(data, tiny_recipe(), tmp_path / "m.keras", seed=0, weights="none")
    rc, _, err = run_cli("run", "--model", str(tmp_path / "m.keras"), "--data", str(data),
                         "--out", str(tmp_path / "o"), *FAST)
    assert rc in (0, status_codes.INPUT_ERROR), err
    if rc:
        one_line_error(rc, err, "split")


def test_list_metrics_into_a_closed_pipe(hostile_results):
    proc = subprocess.run(f"{sys.executable} -m audit gate {hostile_results} --list-metrics "
                          "| head -1", shell=True, capture_output=True, text=True, cwd=ROOT)
    assert proc.returncode == 0 and "Error" not in proc.stderr, proc.stderr


def test_cli_habits(tmp_path, folder, no_model_load):
    rc, _, err = run_cli()
    assert rc == status_codes.INPUT_ERROR and "usage: audit" in err
    rc, _, err = run_cli("run", "--dat", str(folder))
    assert rc == status_codes.INPUT_ERROR and "usage: audit run" in err
    assert "unrecognized arguments: --dat" in err
    rc, _, err = run_cli("run", "--data", str(tmp_path / "missing"))
    one_line_error(rc, err, "missing")


def test_data_alone_uses_the_shipped_model_and_says_so(tmp_path):
    shipped = ROOT / "audit" / "default" / "images"
    rc, out, err = run_cli("run", "--data", str(shipped), "--out", str(tmp_path / "o"),
                           "--no-sim", "--no-report")
    assert rc == 0, err
    assert "using the shipped model" in err and "tiny.keras" in err


def test_interrupted_run_leaves_the_previous_output_whole(folder, tiny_model_file, tmp_path):
    out = tmp_path / "o"
    assert run_cli("run", "--model", str(tiny_model_file), "--data", str(folder), "--out",
                   str(out), "--quiet", "--no-sim")[0] == 0
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    import signal

    # Interrupt the new audit mid-way, as a user's Ctrl-C would, once its staging folder
    # exists. On a fast machine it may finish, or publish, before the signal lands: then
    # it is tried again with a shorter delay (a published audit is whole too).
    def files():
        return {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}

    interrupted = False
    for delay in (1.0, 0.5, 0.2, 0.05, 0.0):
        proc = audit_until_staged(tiny_model_file, folder, out, "--seed", "3")
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=120)
        after = files()
        if proc.returncode == status_codes.INTERRUPTED and after == before:
            interrupted = True
            break
        assert proc.returncode in (0, status_codes.INTERRUPTED), proc.stderr.read()
        before = after  # it finished first: the new audit is the previous output now
    assert interrupted, "every run finished before the interrupt landed"
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o.")]


@pytest.fixture(scope="module")
def hostile_results(shared_audit):
    """The shared small audit's results.json (read-only)."""
    return shared_audit() / "results.json"


def test_two_audits_into_one_out_both_finish_whole(folder, tiny_model_file, tmp_path):
    out = tmp_path / "same"
    args = ["-m", "audit", "run", "--model", str(tiny_model_file), "--data", str(folder),
            "--out", str(out), "--quiet", "--no-sim", "--archive", str(tmp_path / "arch")]
    procs = [subprocess.Popen([sys.executable, *args, "--seed", str(s)], cwd=ROOT,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for s in (1, 2)]
    for p in procs:
        p.wait(timeout=300)
        assert p.returncode == 0, p.stderr.read()
    res = json.loads((out / "results.json").read_text())
    assert res["seed"] in (1, 2)
    from reports.archive import Archive

    arch = Archive(tmp_path / "arch")
    assert arch.verify() == [] and len(arch.entries()) == 2
    by_seed = {json.loads((e / "results.json").read_text())["seed"]: e for e in arch.entries()}
    assert sorted(by_seed) == [1, 2]
    # What is in --out is one audit whole: its report is the one archived with its results.
    same = by_seed[res["seed"]]
    assert (same / "report.html").read_bytes() == (out / "report.html").read_bytes()
    assert (same / "results.json").read_bytes() == (out / "results.json").read_bytes()


def test_a_long_message_is_cut_but_never_its_advice(tiny_model_file, tmp_path, no_model_load):
    """Issue 43: a long path made the one-line error end mid-advice with "…"."""
    out = tmp_path / ("very-long-folder-name-" * 6) / ("and-deeper-" * 8)
    out.mkdir(parents=True)
    (out / "thesis.txt").write_text("mine")
    data = make_folder(tmp_path / "data", per_class=2, seed=4)
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(data),
                         "--out", str(out), *FAST)
    one_line_error(rc, err, "thesis.txt")
    assert err.rstrip().endswith("must be removed by hand)"), err  # the advice, whole
