"""The command line: instant help, named exit codes, one-line errors."""

from __future__ import annotations

import subprocess
import sys

from audit import status_codes
from audit.cli import main


def _run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "audit", *args], capture_output=True,
                          text=True, timeout=120, **kw)


def test_help_does_not_import_tensorflow():
    code = ("import sys; from audit.cli import build_parser; build_parser(); "
            "print('tensorflow' in sys.modules, 'pybullet' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.stdout.strip() == "False False"
    res = _run("--help")
    assert res.returncode == 0 and "train" in res.stdout


def test_version():
    res = _run("--version")
    assert res.returncode == 0 and res.stdout.startswith("waste-audit ")


def test_unknown_command_suggests(capsys):
    assert main(["trian"]) == status_codes.INPUT_ERROR
    assert 'maybe you meant "train"' in capsys.readouterr().err


def test_bad_data_folder_is_one_line_error(tmp_path):
    res = _run("train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "m.keras"),
               "--quiet")
    assert res.returncode == status_codes.INPUT_ERROR
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("audit:")]
    assert len(lines) == 1 and "missing does not exist" in lines[0]
    assert "Traceback" not in res.stderr


def test_bad_out_suffix(tmp_path, capsys):
    rc = main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "m.pt")])
    assert rc == status_codes.INPUT_ERROR
    assert "Received `--out=" in capsys.readouterr().err
