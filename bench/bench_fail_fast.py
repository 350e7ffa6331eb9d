"""How fast bad input is refused, as a user meets it: each case a fresh ``audit`` process,
timed from its start to its exit (wall clock), against the limit the tests once asserted.

These limits were wall-clock assertions in tests/ (they flaked on a loaded 2-core machine);
the tests now assert the order instead (no model loaded, TensorFlow not imported), and the
times are measured here, on a quiet machine, one case at a time:

    KERAS_HOME=../shared/keras python bench/bench_fail_fast.py [--repeat 3]

Prints one row per case (best and median of the repeats) and exits 1 when a case's best
time is over its limit.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import _common  # noqa: E402,F401  (KERAS_HOME, quiet TensorFlow)
from tests.conftest import make_folder  # noqa: E402

MODEL = ROOT / "audit" / "default" / "model" / "tiny.keras"
FAST = ["--quiet", "--no-sim", "--no-report"]


def cases(tmp: Path) -> list[tuple[str, float, list[str], int]]:
    """(name, limit in seconds, arguments, expected exit status) of each case."""
    data = make_folder(tmp / "data", per_class=4, seed=5)
    (tmp / "file").write_text("x")
    (tmp / "bad.keras").write_bytes(b"hello")
    (tmp / "trunc.keras").write_bytes(MODEL.read_bytes()[:2000])
    (tmp / "seed.toml").write_text('seed = "abc"\n')
    unknown = make_folder(tmp / "unknown", per_class=2, seed=6)
    (unknown / "banana").mkdir()
    (unknown / "banana" / "b.jpg").write_bytes(b"")
    cut = make_folder(tmp / "cut", per_class=4, seed=7)
    jpg = next((cut / "glass").glob("*.jpg"))
    jpg.write_bytes(jpg.read_bytes()[:400])
    many = make_folder(tmp / "many", per_class=2, seed=3)
    for i in range(3000):
        (many / "glass" / f"z{i:05d}.jpg").write_bytes(b"")
    run = ["run", "--model", str(MODEL)]
    # A re-audit of unchanged inputs is skipped: the first run, untimed, fills the archive.
    again = [*run, "--data", str(data), "--out", str(tmp / "again"), "--archive",
             str(tmp / "archive"), "--if-changed"]
    subprocess.run([sys.executable, "-m", "audit", *again, *FAST], cwd=ROOT, check=True,
                   capture_output=True)
    return [
        ("--out is a file", 1.0, [*run, "--data", str(data), "--out", str(tmp / "file")], 2),
        ("--data missing", 1.0, ["run", "--data", str(tmp / "missing")], 2),
        ("bad config value", 1.0, ["run", "--config", str(tmp / "seed.toml"), "--data",
                                   str(data), "--out", str(tmp / "o")], 2),
        ("read-only --out", 2.0, [*run, "--data", str(data), "--out",
                                  "/sys/waste-audit-read-only/o"], 2),
        ("not a .keras file", 2.0, ["run", "--model", str(tmp / "bad.keras"), "--data",
                                    str(data), "--out", str(tmp / "o")], 2),
        ("truncated .keras", 2.0, ["run", "--model", str(tmp / "trunc.keras"), "--data",
                                   str(data), "--out", str(tmp / "o")], 2),
        ("a class the model does not know", 3.0, [*run, "--data", str(unknown), "--out",
                                                  str(tmp / "o")], 2),
        ("a truncated JPEG", 2.0, [*run, "--data", str(cut), "--out", str(tmp / "o")], 2),
        ("export --onnx, no check folder", 2.0, ["export", str(MODEL), "--onnx",
                                                 str(tmp / "m.onnx")], 2),
        ("--if-changed, nothing changed", 1.0, again, 0),
        ("3000 empty image files", 15.0, [*run, "--data", str(many), "--out",
                                          str(tmp / "o")], 2),
    ]


def time_case(args: list[str]) -> tuple[float, int]:
    t = time.perf_counter()
    flags = FAST if args[0] == "run" else ["--quiet"]
    proc = subprocess.run([sys.executable, "-m", "audit", *args, *flags], cwd=ROOT,
                          capture_output=True, text=True)
    return time.perf_counter() - t, proc.returncode


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    opts = parser.parse_args()
    over = 0
    with tempfile.TemporaryDirectory() as tmp:
        rows = cases(Path(tmp))
        times: dict[str, list[float]] = {name: [] for name, *_ in rows}
        # Interleaved: one pass over every case per repeat, so load drifts hit all alike.
        for _ in range(opts.repeat):
            for name, _, args, expected in rows:
                seconds, rc = time_case(args)
                if rc != expected:
                    print(f"{name}: exit {rc}, expected {expected}", file=sys.stderr)
                    return 1
                times[name].append(seconds)
    print("| case | limit (s) | best (s) | median (s) |\n|---|---|---|---|")
    for name, limit, _, _ in rows:
        best, median = min(times[name]), statistics.median(times[name])
        over += best > limit
        print(f"| {name} | {limit:.1f} | {best:.2f} | {median:.2f} |")
    return 1 if over else 0


if __name__ == "__main__":
    sys.exit(main())
