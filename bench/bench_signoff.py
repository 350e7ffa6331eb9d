"""Signed sign-off at size: one approval, a verify of N entries with approvals, and an
attestation check.

Entries are synthetic audits (bench_archive's: a ~1 MB results.json, a report, 9 assets);
every tenth is approved with a reviewer's ed25519 key and one approval is revoked, so verify
checks every approval's SSHSIG signature as well as every file and link. The attestation
check is `audit attest verify` of the shipped model against an attestation signed here, in a
fresh process (what a robot's update job pays, interpreter start-up included).

    .venv/bin/python bench/bench_signoff.py --entries 200
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _common import archived_audit_folder  # noqa: E402


def main() -> None:
    from audit.config import DEFAULT_MODEL
    from audit.core.signing import load_signing_key
    from reports import approvals
    from reports.archive import Archive
    from reports.attestation import PAYLOAD_TYPE, statement
    from tests.conftest import make_key

    ap = argparse.ArgumentParser()
    ap.add_argument("--entries", type=int, default=200)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        audit = tmp / "audit"
        results = archived_audit_folder(audit)
        keyfile, line = make_key(tmp / "keys", "reviewer")
        signers = tmp / "allowed_signers"
        signers.write_text(line + "\n")
        key = load_signing_key(keyfile)
        arch = Archive(tmp / "arch")
        approvals.init_signers(arch, str(signers))
        approve_s = []
        for k in range(args.entries):
            entry = arch.add(audit, results)
            if k % 10 == 0:
                t = time.perf_counter()
                approvals.approve(arch, entry.name, key, "bench")
                approve_s.append(time.perf_counter() - t)
                last = entry.name
        approvals.revoke(arch, last, key)
        t = time.perf_counter()
        problems = arch.verify(allowed_signers=str(signers))
        verify_s = time.perf_counter() - t
        t = time.perf_counter()
        state = approvals.approval_state(arch, str(signers))
        state_s = time.perf_counter() - t
        # An attestation of the shipped model, checked by the CLI in a fresh process.
        from audit.core.provenance import sha256_file
        from audit.core.signing import dsse_sign

        st = statement({"model": {"file": DEFAULT_MODEL.name,
                                  "sha256": sha256_file(DEFAULT_MODEL)},
                        "data": {"eval": {"fingerprint": "0" * 64}},
                        "gate": {"status": "pass", "enforced": True}}, "0" * 64)
        env = dsse_sign(key, PAYLOAD_TYPE, json.dumps(st).encode())
        (tmp / "att.json").write_text(json.dumps(env))
        t = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "audit", "attest", "verify",
                               str(DEFAULT_MODEL), "--attestation", str(tmp / "att.json"),
                               "--allowed-signers", str(signers), "--require-pass"],
                              cwd=ROOT, capture_output=True, text=True)
        attest_s = time.perf_counter() - t
        median = sorted(approve_s)[len(approve_s) // 2]
        print(f"{args.entries} entries, {len(approve_s)} signed approvals, 1 revocation")
        print(f"approve: median {median * 1000:.0f} ms (lock, replay of the log's approvals, "
              "SSHSIG, append, index.html)")
        print(f"verify (every file, link and signature): {verify_s:.2f} s, "
              f"{len(problems)} problems; approval state alone {state_s * 1000:.0f} ms "
              f"(baseline {state.entry})")
        print(f"attest verify in a fresh process: {attest_s:.2f} s, exit {proc.returncode}: "
              f"{proc.stdout.strip()[:80]}")


if __name__ == "__main__":
    main()
