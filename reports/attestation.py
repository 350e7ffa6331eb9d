"""Signed audit attestations: an in-toto Statement in a DSSE envelope.

``audit run --sign KEY`` (or ``audit attest RESULTS --key KEY``) writes
``attestation.intoto.json`` beside results.json: a DSSE envelope (payload type
``application/vnd.in-toto+json``) around an in-toto Statement v1 whose subjects are the
model file and the results.json (by sha256) and whose predicate
(:data:`PREDICATE_TYPE`) holds the verdict, the gate outcome, the data fingerprint, the
tool version and the config's hash. ``audit attest verify MODEL --attestation FILE
--allowed-signers FILE`` tells a robot's update job whether this exact model file was
audited, by whom, and whether its gate passed.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from audit.core.errors import AuditError
from audit.core.files import atomic_write_json
from audit.core.signing import Signer, SigningKey, dsse_sign, dsse_verify

FILE = "attestation.intoto.json"
PAYLOAD_TYPE = "application/vnd.in-toto+json"
STATEMENT_TYPE = "https://in-toto.io/Statement/v1"
PREDICATE_TYPE = "https://waste-audit.dev/attestation/audit/v1"


class AttestationError(AuditError):
    """An attestation file that cannot be read."""


def config_sha256(config: dict) -> str:
    """sha256 of the effective config as canonical JSON."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def statement(results: dict, results_sha256: str) -> dict:
    """The in-toto Statement of one audit (read from its results.json only)."""
    gate = results.get("gate") or {}
    return {
        "_type": STATEMENT_TYPE,
        "subject": [
            {"name": results["model"]["file"], "digest": {"sha256": results["model"]["sha256"]}},
            {"name": "results.json", "digest": {"sha256": results_sha256}},
        ],
        "predicateType": PREDICATE_TYPE,
        "predicate": {
            "verdict": gate.get("status"),
            "gate": {k: gate.get(k) for k in ("status", "enforced", "strict", "counts",
                                                "rules_file", "fail_reasons")},
            "data_fingerprint": results["data"]["eval"]["fingerprint"],
            "tool": results.get("tool"),
            "schema_version": results.get("schema_version"),
            "config_sha256": config_sha256(results.get("config") or {}),
            "audited_at": results.get("created_at"),
            "flags": sorted({f.get("code", "") for f in results.get("flags") or []}),
        },
    }


def write_attestation(results_path: str | Path, key: SigningKey,
                      out: str | Path | None = None, model: str | Path | None = None) -> Path:
    """Sign the Statement of the audit at ``results_path``; the file written.

    The model file it names is hashed again (``model``, default the path results.json
    records): an edited results.json, or another model, is refused, never signed."""
    from audit.core.files import check_output_file
    from audit.core.itemtable import audit_files
    from audit.core.results import load_results

    results_path = Path(results_path)
    if results_path.is_dir():
        results_path = results_path / "results.json"
    target = check_output_file(Path(out) if out else results_path.parent / FILE, "--out",
                               audit_files(results_path))
    if target.is_file() and not _is_envelope(target):
        # Never over a file that is not an attestation (a model, a results.json elsewhere).
        raise AttestationError(f"--out {target} exists and is not an attestation, so it is "
                               "not replaced", "give --out a new file, or an earlier "
                               "attestation.intoto.json")
    results = load_results(results_path)
    _check_model(results, Path(model) if model else Path(str(results["model"].get("path"))))
    digest = hashlib.sha256(results_path.read_bytes()).hexdigest()
    payload = json.dumps(statement(results, digest), sort_keys=True,
                         separators=(",", ":")).encode("utf-8")
    return atomic_write_json(target, dsse_sign(key, PAYLOAD_TYPE, payload))


def _check_model(results: dict, model: Path) -> None:
    from audit.core.provenance import sha256_file

    fix = "pass --model FILE: the model file this audit audited"
    if not model.is_file():
        raise AttestationError(f"the audited model {model} is not there to hash", fix)
    actual = sha256_file(model)
    if actual != results["model"]["sha256"]:
        raise AttestationError(f"{model} has sha256 {actual[:16]}…, but results.json says the "
                               f"audited model's is {str(results['model']['sha256'])[:16]}… "
                               "(results.json edited, or another model): not signed", fix)


def _is_envelope(path: Path) -> bool:
    try:
        if path.stat().st_size > MAX_BYTES:
            return False
        env = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError, RecursionError):
        return False
    return isinstance(env, dict) and env.get("payloadType") == PAYLOAD_TYPE


#: An attestation is a few kB: one Statement, one signature per signing key. Larger files
#: and longer signature lists are refused before any is checked (each check is an ed25519
#: verification per allowed signer).
MAX_BYTES = 1 << 20
MAX_SIGNATURES = 16


def read_envelope(path: str | Path) -> dict:
    path = Path(path)
    fix = "pass the attestation.intoto.json written by `audit run --sign`"
    try:
        size = path.stat().st_size
        if size > MAX_BYTES:
            raise AttestationError(f"attestation {path} is {size} bytes, more than an "
                                   f"attestation holds ({MAX_BYTES} at most)", fix)
        env = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise AttestationError(f"attestation {path} does not exist",
                               "pass the attestation.intoto.json written by `audit run "
                               "--sign`") from None
    except RecursionError:
        raise AttestationError(f"attestation {path} is nested too deeply to be JSON an "
                               "attestation holds", fix) from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise AttestationError(f"attestation {path} is not JSON ({str(exc)[:80]})",
                               fix) from None
    if not isinstance(env, dict) or not {"payload", "payloadType", "signatures"} <= set(env):
        raise AttestationError(f"attestation {path} is not a DSSE envelope", fix)
    sigs = env["signatures"]
    if not isinstance(sigs, list) or len(sigs) > MAX_SIGNATURES:
        count = len(sigs) if isinstance(sigs, list) else "no list of"
        raise AttestationError(f"attestation {path} holds {count} signatures "
                               f"({MAX_SIGNATURES} at most)", fix)
    return env


def check(envelope: dict, signers: list[Signer]) -> tuple[dict | None, Signer | None, str]:
    """(the Statement, its signer, "") when an allowed signer signed a waste-audit
    Statement, else (None, None, why)."""
    verified = dsse_verify(envelope, signers)
    if verified is None:
        return None, None, ("not signed by a key in allowed_signers (or edited after "
                            "signing)")
    payload, signer = verified
    if envelope.get("payloadType") != PAYLOAD_TYPE:
        return None, None, f"payload type {envelope.get('payloadType')!r} is not in-toto"
    try:
        st = json.loads(payload.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None, None, "its payload is not JSON"
    if not isinstance(st, dict) or st.get("_type") != STATEMENT_TYPE \
            or st.get("predicateType") != PREDICATE_TYPE \
            or not isinstance(st.get("subject"), list) \
            or not isinstance(st.get("predicate"), dict) \
            or not isinstance(st["predicate"].get("gate") or {}, dict):
        return None, None, "it is not a waste-audit Statement"
    return st, signer, ""


def subject_digests(st: dict) -> dict[str, str]:
    """name -> sha256 of a Statement's subjects."""
    out = {}
    for s in st["subject"]:
        if isinstance(s, dict) and isinstance(s.get("digest"), dict):
            out[str(s.get("name"))] = str(s["digest"].get("sha256"))
    return out


def _unverified_statement(envelope: dict) -> dict | None:
    import base64

    try:
        st = json.loads(base64.b64decode(envelope["payload"], validate=True).decode("utf-8"))
    except (RecursionError, KeyError, TypeError, ValueError, UnicodeDecodeError):
        return None
    return st if isinstance(st, dict) and isinstance(st.get("subject"), list) else None


def entry_problems(folder: Path, results_sha256: str | None,
                   signers: list[Signer] | None) -> list[str]:
    """What is wrong with an archive entry's attestation (none when it has none): it must
    cover the entry's results.json and, with ``signers`` (``--attestation-signers``: the
    keys of the jobs that sign audits, not the reviewers'), be signed by one of them."""
    path = folder / FILE
    if not path.is_file():
        return []
    try:
        env = read_envelope(path)
    except AttestationError as exc:
        return [f"{FILE}: {exc.message}"]
    if signers is not None:
        st, _, why = check(env, signers)
        if st is None:
            return [f"{FILE}: {why}"]
    else:
        st = _unverified_statement(env)
        if st is None:
            return [f"{FILE}: its payload is not an in-toto Statement"]
    if subject_digests(st).get("results.json") != results_sha256:
        return [f"{FILE}: does not cover this entry's results.json"]
    return []
