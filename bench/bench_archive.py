"""Archive at size: time of one append and of verify for an archive of N entries.

Entries are synthetic audits (a results.json of ~1 MB like a 600-item audit, a report and
8 thumbnails), so the numbers are the archive's own cost, not an audit's.

    .venv/bin/python bench/bench_archive.py --entries 200
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _common import archived_audit_folder  # noqa: E402


def main() -> None:
    from reports.archive import Archive

    ap = argparse.ArgumentParser()
    ap.add_argument("--entries", type=int, default=200)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        audit = Path(tmp) / "audit"
        results = archived_audit_folder(audit)
        arch = Archive(Path(tmp) / "arch")
        times = []
        for _ in range(args.entries):
            t = time.perf_counter()
            arch.add(audit, results)
            times.append(time.perf_counter() - t)
        t = time.perf_counter()
        problems = arch.verify()
        verify_s = time.perf_counter() - t
        size = (audit / "results.json").stat().st_size / 1e6
        print(f"{args.entries} entries of {size:.1f} MB results.json + report + 9 assets")
        median = sorted(times)[len(times) // 2]
        print(f"append: first {times[0] * 1000:.0f} ms, median {median * 1000:.0f} ms, "
              f"last {times[-1] * 1000:.0f} ms (index.html with its trend chart included)")
        print(f"verify: {verify_s:.2f} s ({len(problems)} problems)")


if __name__ == "__main__":
    main()
