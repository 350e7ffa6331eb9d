"""``audit attest RESULTS --key KEY`` signs an audit's attestation; ``audit attest verify
MODEL --attestation FILE --allowed-signers FILE [--require-pass]`` checks one (exit 0 when
this exact model file was audited and signed by an allowed signer, 1 otherwise)."""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", nargs="+", metavar="RESULTS | verify MODEL",
                   help="a results.json (or its folder) to sign, or `verify MODEL`")
    p.add_argument("--key", help="sign with this OpenSSH ed25519 private key")
    p.add_argument("--out", help="where the attestation goes (default: "
                   "attestation.intoto.json beside results.json)")
    p.add_argument("--model", help="sign: the audited model file, hashed again and "
                   "compared with results.json (default: the path results.json records)")
    p.add_argument("--attestation", help="verify: the attestation file")
    p.add_argument("--allowed-signers", help="verify: who may sign (ssh-keygen's "
                   "allowed_signers format)")
    p.add_argument("--require-pass", action="store_true",
                   help="verify: exit 1 unless the audit's gate passed")


def run(args: argparse.Namespace) -> int:
    from audit import status_codes
    from audit.core.errors import ConfigError

    if args.target[0] == "verify":
        if len(args.target) != 2 or not args.attestation or not args.allowed_signers:
            raise ConfigError("usage: audit attest verify MODEL --attestation FILE "
                              "--allowed-signers FILE [--require-pass]")
        return _verify(args.target[1], args)
    if len(args.target) != 1 or not args.key:
        raise ConfigError("usage: audit attest RESULTS --key KEYFILE [--out FILE]")
    from audit.core.signing import load_signing_key
    from reports.attestation import write_attestation

    key = load_signing_key(args.key)
    path = write_attestation(args.target[0], key, args.out, model=args.model)
    print(f"wrote {path} (signed with {key.public.fingerprint})")
    return status_codes.SUCCESS


def _verify(model: str, args: argparse.Namespace) -> int:
    from pathlib import Path

    from audit import status_codes
    from audit.core.errors import ModelError
    from audit.core.provenance import sha256_file
    from audit.core.signing import read_allowed_signers
    from reports.attestation import check, read_envelope, subject_digests

    signers, _ = read_allowed_signers(args.allowed_signers)
    envelope = read_envelope(args.attestation)
    path = Path(model)
    if not path.is_file():
        raise ModelError(f"model file {path} does not exist", "pass the model file to deploy")
    digest = sha256_file(path)
    st, signer, why = check(envelope, signers)
    if st is None:
        print(f"NOT VERIFIED: attestation {args.attestation}: {why}")
        return status_codes.GATE_FAILED
    # The model subject only: a results.json given as MODEL matches its own subject.
    models = {n: d for n, d in subject_digests(st).items() if n != "results.json"}
    if digest not in models.values():
        print(f"NOT VERIFIED: attestation {args.attestation} does not cover this file "
              f"({path}, sha256 {digest[:16]}…)")
        return status_codes.GATE_FAILED
    pred = st["predicate"]
    gate = pred.get("gate") or {}
    enforced = "" if gate.get("enforced") else " (not enforced during the audit)"
    print(f"verified: {path} (sha256 {digest[:16]}…) was audited at {pred.get('audited_at')} "
          f"by waste-audit {(pred.get('tool') or {}).get('version')}; attestation signed by "
          f"{signer.identity} ({signer.key.fingerprint}); gate {gate.get('status')}{enforced}")
    if args.require_pass and gate.get("status") != "pass":
        print(f"NOT PASSED: the audit's gate was {gate.get('status')!r}, and --require-pass "
              "was given")
        return status_codes.GATE_FAILED
    return status_codes.SUCCESS
