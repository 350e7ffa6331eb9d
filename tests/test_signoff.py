"""Sign-offs bound to a reviewer: signed approvals, revocations, signers, attestations."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from audit import status_codes
from audit.cli import main
from reports.archive import Archive
from reports.archive_log import canonical, record_link
from tests.conftest import FAST, make_folder, make_key


@pytest.fixture(scope="module")
def signed(tmp_path_factory, tiny_model_file):
    """An archive of two real audits, reviewers alice (allowed) and mallory (not)."""
    tmp = tmp_path_factory.mktemp("signoff")
    data = make_folder(tmp / "data", per_class=6, seed=4)
    arch = tmp / "arch"
    for seed in (1, 2):
        assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                     str(tmp / f"o{seed}"), "--archive", str(arch), "--seed", str(seed),
                     *FAST]) == 0
    alice, line_a = make_key(tmp / "keys", "alice")
    mallory, _ = make_key(tmp / "keys", "mallory")
    signers = tmp / "allowed_signers"
    signers.write_text(f"# reviewers\n{line_a}\n")
    assert main(["archive", "init", str(arch), "--allowed-signers", str(signers)]) == 0
    rules = tmp / "rules.toml"
    rules.write_text('[[rule]]\nmetric = "performance.accuracy"\nmax_drop = 0.0\n'
                     '[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = 0\n')
    return {"tmp": tmp, "arch": arch, "alice": alice, "mallory": mallory,
            "signers": signers, "rules": rules, "out": tmp / "o2", "data": data}


@pytest.fixture
def arch(signed, tmp_path):
    copy = tmp_path / "arch"
    shutil.copytree(signed["arch"], copy)
    return copy


def gate(signed, arch: Path, *extra: str) -> int:
    return main(["gate", str(signed["out"]), "--rules", str(signed["rules"]), "--baseline",
                 "approved", "--archive", str(arch), *extra])


def approve(arch: Path, entry: str, key: Path, *extra: str) -> int:
    return main(["archive", "approve", str(arch), entry, "--key", str(key), *extra])


def lines(arch: Path) -> list[dict]:
    return [json.loads(x) for x in (arch / "chain.jsonl").read_text().splitlines()]


def test_a_valid_signed_approval_is_the_baseline(signed, arch, capsys):
    first = Archive(arch).entries()[0].name
    assert approve(arch, "1", signed["alice"], "--note", "reviewed") == 0
    rec = lines(arch)[-1]
    assert rec["kind"] == "approval" and rec["signer"]["identity"] == "alice@example.org"
    assert rec["entry"] == first and rec["note"] == "reviewed"
    capsys.readouterr()
    assert gate(signed, arch) in (0, 1)
    out = capsys.readouterr().out
    assert "vs baseline" in out and "no baseline" not in out
    assert main(["archive", "verify", str(arch)]) == 0
    assert main(["archive", "show", str(arch), "1"]) == 0
    assert "APPROVED baseline, signed by alice@example.org" in capsys.readouterr().out


def test_a_hand_written_approved_json_is_not_used_and_verify_names_it(signed, arch, capsys):
    from audit.core.provenance import sha256_file

    e = Archive(arch).entries()[0]
    (arch / "approved.json").write_text(json.dumps({
        "entry": e.name, "approved_by": "alice", "approved_at": "2026-12-16T00:00:00Z",
        "results_sha256": sha256_file(e / "results.json")}))
    capsys.readouterr()
    assert gate(signed, arch) == status_codes.INPUT_ERROR
    assert "unsigned" in capsys.readouterr().err
    assert main(["archive", "verify", str(arch)]) == status_codes.GATE_FAILED
    assert "approved.json: an unsigned approval" in capsys.readouterr().out
    # Accepted only when asked, and the outcome says so.
    assert gate(signed, arch, "--accept-unsigned") in (0, 1)
    assert "UNSIGNED approval" in capsys.readouterr().out


def test_a_key_not_on_the_list_cannot_approve_nor_be_forged_in(signed, arch, capsys):
    assert approve(arch, "1", signed["mallory"]) == status_codes.INPUT_ERROR
    assert "not in allowed_signers" in capsys.readouterr().err
    # Forged: mallory writes a well-formed, correctly signed and linked line by hand.
    from audit.core.signing import load_signing_key, sshsig_sign

    a = Archive(arch)
    key = load_signing_key(signed["mallory"])
    name = a.entries()[0].name
    files = a.manifest_files(name)
    with a.locked("forgery"):
        a.append({"kind": "approval", "entry": name,
                  "manifest_sha256": a.entry_record(name)["manifest_sha256"],
                  "results_sha256": files["results.json"],
                  "signer": {"identity": "alice@example.org",
                             "fingerprint": key.public.fingerprint, "key": key.public.openssh},
                  "at": "2026-12-16T00:00:00Z", "note": None},
                 sign=lambda m: sshsig_sign(key, m))
    capsys.readouterr()
    assert main(["archive", "verify", str(arch)]) == status_codes.GATE_FAILED
    assert "which is not in allowed_signers" in capsys.readouterr().out
    assert gate(signed, arch) == status_codes.INPUT_ERROR
    assert "cannot be trusted" in capsys.readouterr().err


@pytest.mark.parametrize("field, value", [
    ("entry", None), ("at", "2030-01-01T00:00:00Z"), ("note", "edited"),
    ("results_sha256", "0" * 64), ("signer.identity", "bob@example.org")])
def test_editing_any_field_of_an_approval_is_caught(signed, arch, capsys, field, value):
    assert approve(arch, "1", signed["alice"]) == 0
    recs = lines(arch)
    rec = recs[-1]
    if field == "entry":
        value = Archive(arch).entries()[1].name
    if "." in field:
        outer, inner = field.split(".")
        rec[outer][inner] = value
    else:
        rec[field] = value
    rec["link"] = record_link(rec)  # the attacker recomputes the link too
    recs[-1] = rec
    (arch / "chain.jsonl").write_text("".join(json.dumps(r, sort_keys=True) + "\n"
                                              for r in recs))
    capsys.readouterr()
    assert main(["archive", "verify", str(arch)]) == status_codes.GATE_FAILED
    assert "signature does not verify" in capsys.readouterr().out
    assert gate(signed, arch) == status_codes.INPUT_ERROR


def test_two_approvals_and_a_revocation_leave_the_right_baseline(signed, arch):
    from reports.approvals import approval_state

    names = [e.name for e in Archive(arch).entries()]
    assert approve(arch, "1", signed["alice"]) == 0
    assert approve(arch, "2", signed["alice"]) == 0
    assert approval_state(Archive(arch)).entry == names[1]
    assert main(["archive", "revoke", str(arch), names[1], "--key", str(signed["alice"]),
                 "--note", "wrong data"]) == 0
    state = approval_state(Archive(arch))
    assert state.valid and state.entry == names[0]
    assert main(["archive", "revoke", str(arch), names[0], "--key",
                 str(signed["alice"])]) == 0
    assert approval_state(Archive(arch)).entry is None
    assert main(["archive", "verify", str(arch)]) == 0


def test_an_approved_baseline_edited_after_approval_is_refused(signed, arch, capsys):
    assert approve(arch, "1", signed["alice"]) == 0
    results = Archive(arch).entries()[0] / "results.json"
    doc = json.loads(results.read_text())
    doc["checks"]["performance"]["accuracy"] = 0.99
    results.write_text(json.dumps(doc))
    capsys.readouterr()
    assert gate(signed, arch) == status_codes.INPUT_ERROR
    assert "cannot be trusted" in capsys.readouterr().err


def test_signers_change_only_by_a_current_signer(signed, arch, tmp_path, capsys):
    bob, line_b = make_key(tmp_path / "k", "bob")
    new = tmp_path / "new_signers"
    new.write_text(line_b + "\n")
    assert main(["archive", "signers", str(arch), str(new), "--key",
                 str(signed["mallory"])]) == status_codes.INPUT_ERROR
    assert main(["archive", "signers", str(arch), str(new), "--key",
                 str(signed["alice"])]) == 0
    assert approve(arch, "1", signed["alice"]) == status_codes.INPUT_ERROR  # alice is out
    assert approve(arch, "1", bob) == 0
    assert main(["archive", "init", str(arch), "--allowed-signers",
                 str(new)]) == status_codes.INPUT_ERROR  # only once
    (arch / "allowed_signers").write_text(f"{line_b}\n{line_b}\n")
    capsys.readouterr()
    assert main(["archive", "verify", str(arch)]) == status_codes.GATE_FAILED
    assert "allowed_signers differs" in capsys.readouterr().out
    # An outside list wins: with alice's list, bob's approval is not allowed.
    assert gate(signed, arch, "--allowed-signers", str(signed["signers"])) == \
        status_codes.INPUT_ERROR


def test_every_log_field_is_covered_and_bad_types_exit_1(signed, arch, capsys):
    recs = lines(arch)
    recs[0]["archived_at"] = "1999-01-01T00:00:00Z"
    (arch / "chain.jsonl").write_text("".join(json.dumps(r) + "\n" for r in recs))
    capsys.readouterr()
    assert main(["archive", "verify", str(arch)]) == status_codes.GATE_FAILED
    out = capsys.readouterr().out
    assert "link hash does not match" in out and "index.html is derived" in out
    with open(arch / "chain.jsonl", "a") as fh:
        fh.write(json.dumps({"seq": "x", "entry": 5, "manifest_sha256": None,
                             "previous": [], "link": {}}) + "\n")
    assert main(["archive", "verify", str(arch)]) == status_codes.GATE_FAILED
    assert "is not a valid log line" in capsys.readouterr().out


def test_attestation_verifies_for_the_audited_model_only(signed, tmp_path, tiny_model_file,
                                                         capsys):
    out = tmp_path / "o"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(signed["data"]),
                 "--out", str(out), "--gate", "--rules", str(signed["rules"]),
                 "--sign", str(signed["alice"]), *FAST]) == 0
    att = out / "attestation.intoto.json"
    env = json.loads(att.read_text())
    assert env["payloadType"] == "application/vnd.in-toto+json"
    verify = ["attest", "verify", str(tiny_model_file), "--attestation", str(att),
              "--allowed-signers", str(signed["signers"]), "--require-pass"]
    capsys.readouterr()
    assert main(verify) == 0
    assert "signed by alice@example.org" in capsys.readouterr().out
    changed = tmp_path / "changed.keras"
    data = bytearray(tiny_model_file.read_bytes())
    data[len(data) // 2] ^= 1
    changed.write_bytes(bytes(data))
    verify[2] = str(changed)
    assert main(verify) == status_codes.GATE_FAILED
    assert "does not cover this file" in capsys.readouterr().out
    other, line = make_key(tmp_path / "k", "eve")
    (tmp_path / "eve_signers").write_text(line + "\n")
    verify[2], verify[6] = str(tiny_model_file), str(tmp_path / "eve_signers")
    assert main(verify) == status_codes.GATE_FAILED


def _written(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


@pytest.mark.parametrize("make, expect", [
    (lambda d: d / "missing", "does not exist"),
    (lambda d: _written(d / "pub", "ssh-ed25519 AAAA x"), "is a public key; signing needs"),
    (lambda d: _written(d / "garbage", "not a key at all"), "not an OpenSSH or PEM private"),
    (lambda d: make_key(d, "locked", passphrase="s3cret")[0], "protected by a passphrase"),
])
def test_bad_keys_are_one_line_exit_2(signed, arch, tmp_path, capsys, make, expect,
                                      monkeypatch):
    monkeypatch.delenv("WASTE_AUDIT_KEY_PASSPHRASE", raising=False)
    key = make(tmp_path)
    capsys.readouterr()
    assert approve(arch, "1", key) == status_codes.INPUT_ERROR
    err = capsys.readouterr().err
    assert expect in err and len(err.strip().splitlines()) == 1


def test_passphrase_from_the_environment(signed, arch, tmp_path, monkeypatch):
    key, line = make_key(tmp_path, "carol", passphrase="s3cret")
    monkeypatch.setenv("WASTE_AUDIT_KEY_PASSPHRASE", "wrong")
    assert approve(arch, "1", key) == status_codes.INPUT_ERROR
    monkeypatch.setenv("WASTE_AUDIT_KEY_PASSPHRASE", "s3cret")
    signers = tmp_path / "s"
    signers.write_text(line + "\n")
    # A list of one's own cannot widen the archive's signers (issue 42.6) ...
    assert approve(arch, "1", key, "--allowed-signers", str(signers)) == \
        status_codes.INPUT_ERROR
    # ... a current signer adds carol; then her passphrase-protected key signs.
    assert main(["archive", "signers", str(arch), str(signers), "--key",
                 str(signed["alice"])]) == 0
    assert approve(arch, "1", key, "--allowed-signers", str(signers)) == 0


def test_a_bad_allowed_signers_file_is_exit_2(signed, arch, tmp_path, capsys):
    bad = tmp_path / "bad"
    bad.write_text("alice@example.org ssh-ed25519 !!!notbase64\n")
    capsys.readouterr()
    assert gate(signed, arch, "--allowed-signers", str(bad)) == status_codes.INPUT_ERROR
    assert "line 1" in capsys.readouterr().err


@pytest.mark.skipif(shutil.which("ssh-keygen") is None, reason="ssh-keygen not installed")
def test_approvals_verify_with_ssh_keygen(signed, arch, tmp_path, capsys):
    """An approval's signature is plain SSHSIG: OpenSSH itself accepts what `audit archive
    export-signature` writes out, and refuses it once the message is changed."""
    assert approve(arch, "1", signed["alice"]) == 0
    rec = lines(arch)[-1]
    capsys.readouterr()
    assert main(["archive", "export-signature", str(arch), str(rec["seq"]), "--out",
                 str(tmp_path / "sig")]) == 0
    printed = capsys.readouterr().out
    msg = tmp_path / "sig" / f"archive-line-{rec['seq']}.msg"
    assert f"-I alice@example.org -n waste-audit -s {msg}.sig" in printed
    assert msg.read_bytes() == canonical(rec, "link", "signature")
    verify = ["ssh-keygen", "-Y", "verify", "-f", str(signed["signers"]), "-I",
              "alice@example.org", "-n", "waste-audit", "-s", f"{msg}.sig"]
    with open(msg, "rb") as fh:
        proc = subprocess.run(verify, stdin=fh, capture_output=True)
    assert proc.returncode == 0, proc.stderr
    proc = subprocess.run(verify, input=msg.read_bytes().replace(b"alice", b"mallory"),
                          capture_output=True)
    assert proc.returncode != 0
    # Not a signed line, or into the archive itself: one line, exit 2.
    assert main(["archive", "export-signature", str(arch), "1", "--out",
                 str(tmp_path)]) == status_codes.INPUT_ERROR
    assert main(["archive", "export-signature", str(arch), str(rec["seq"]), "--out",
                 str(arch)]) == status_codes.INPUT_ERROR


# -- issue 42: a sign-off nobody can steer --------------------------------------------------
def _baseline_of(signed, arch: Path, capsys) -> tuple[int, str]:
    """The gate's exit status, and the baseline entry it used or what it said."""
    from reports.approvals import trusted_baseline

    capsys.readouterr()
    rc = gate(signed, arch)
    out = capsys.readouterr()
    if rc == status_codes.INPUT_ERROR:
        return rc, out.out + out.err
    return rc, trusted_baseline(Archive(arch))[0].name


def _approve_two_revoke_second(signed, arch: Path) -> list[str]:
    names = [e.name for e in Archive(arch).entries()]
    assert approve(arch, "1", signed["alice"]) == 0
    assert approve(arch, "2", signed["alice"]) == 0
    assert main(["archive", "revoke", str(arch), "2", "--key", str(signed["alice"])]) == 0
    return names


def _edit_log(arch: Path, edit) -> None:
    raw = (arch / "chain.jsonl").read_bytes()
    (arch / "chain.jsonl").write_bytes(edit(raw))


def _cut_byte_mid_last_line(raw: bytes) -> bytes:
    start = raw.rstrip(b"\n").rfind(b"\n") + 1
    return raw[:start + 20] + raw[start + 21:]


def _seq_as_string(raw: bytes) -> bytes:
    recs = [json.loads(x) for x in raw.splitlines()]
    recs[-1]["seq"] = str(recs[-1]["seq"])
    return b"".join(json.dumps(r, sort_keys=True).encode() + b"\n" for r in recs)


def _delete_line(n: int):
    return lambda raw: b"".join(x + b"\n" for k, x in enumerate(raw.splitlines()) if k != n)


@pytest.mark.parametrize("damage, where", [
    (_cut_byte_mid_last_line, "line 6"),
    (_seq_as_string, "field 'seq' is missing or not an integer"),
    (_delete_line(2), "line 3"),  # the signers record, mid-log
])
def test_a_damaged_log_is_never_replayed_into_a_baseline(signed, arch, capsys, damage, where):
    names = _approve_two_revoke_second(signed, arch)
    assert _baseline_of(signed, arch, capsys)[1] == names[0]
    _edit_log(arch, damage)
    assert main(["archive", "verify", str(arch)]) == status_codes.GATE_FAILED
    rc, said = _baseline_of(signed, arch, capsys)
    assert rc == status_codes.INPUT_ERROR, said  # the revoked entry never comes back
    assert "the log is damaged" in said and where in said, said


def test_an_approval_copied_from_another_archive_is_refused(signed, arch, tmp_path, capsys):
    other = tmp_path / "other"
    shutil.copytree(signed["arch"], other)
    assert approve(other, "2", signed["alice"]) == 0
    copied = (other / "chain.jsonl").read_bytes().splitlines()[-1]
    assert approve(arch, "1", signed["alice"]) == 0
    _edit_log(arch, lambda raw: raw + copied + b"\n")  # validly signed, links elsewhere
    rc, said = _baseline_of(signed, arch, capsys)
    assert rc == status_codes.INPUT_ERROR and "the log is damaged" in said
    capsys.readouterr()
    assert main(["archive", "verify", str(arch)]) == status_codes.GATE_FAILED
    assert "does not link to the line before it" in capsys.readouterr().out


def test_a_lost_final_newline_does_not_un_revoke(signed, arch, capsys):
    names = _approve_two_revoke_second(signed, arch)
    _edit_log(arch, lambda raw: raw.rstrip(b"\n"))
    assert main(["archive", "verify", str(arch)]) == 0  # the last line is whole
    assert _baseline_of(signed, arch, capsys)[1] == names[0]
    # The next append restores the newline instead of writing into the line.
    assert main(["archive", "revoke", str(arch), "1", "--key", str(signed["alice"])]) == 0
    assert main(["archive", "verify", str(arch)]) == 0
    assert lines(arch)[-1]["kind"] == "revocation" and len(lines(arch)) == 7


@pytest.mark.parametrize("command", ["revoke", "approve", "signers", "init"])
def test_every_append_repairs_a_torn_last_line_first(signed, arch, capsys, command):
    assert approve(arch, "1", signed["alice"]) == 0
    good = (arch / "chain.jsonl").read_bytes()
    _edit_log(arch, lambda raw: raw + b'{"v": 2, "seq": 5, "kind": "appro')  # killed mid-write
    capsys.readouterr()
    assert main(["archive", "verify", str(arch)]) == status_codes.GATE_FAILED
    assert "ends in a torn line" in capsys.readouterr().out
    assert gate(signed, arch) == status_codes.INPUT_ERROR  # nothing trusts it meanwhile
    key = ["--key", str(signed["alice"])]
    args = {"revoke": ["revoke", str(arch), "1", *key],
            "approve": ["approve", str(arch), "2", *key],
            "signers": ["signers", str(arch), str(signed["signers"]), *key],
            "init": ["init", str(arch), "--allowed-signers", str(signed["signers"])]}[command]
    rc = main(["archive", *args])
    assert "cut off a torn last line" in capsys.readouterr().err
    assert (arch / "chain.jsonl").read_bytes().startswith(good)
    if command == "init":  # refused (it has signers), but the tail is repaired all the same
        assert rc == status_codes.INPUT_ERROR
        assert (arch / "chain.jsonl").read_bytes() == good
    else:
        assert rc == 0 and len(lines(arch)) == 5
    assert main(["archive", "verify", str(arch)]) == 0


def test_an_outside_signers_list_cannot_widen_who_appends(signed, arch, tmp_path, capsys):
    from audit.core.signing import load_signing_key

    mallory_list = tmp_path / "mallory_signers"
    mallory_list.write_text("mallory@example.org "
                            f"{load_signing_key(signed['mallory']).public.openssh}\n")
    before = (arch / "chain.jsonl").read_bytes()
    capsys.readouterr()
    assert approve(arch, "1", signed["mallory"], "--allowed-signers",
                   str(mallory_list)) == status_codes.INPUT_ERROR
    assert "not in allowed_signers" in capsys.readouterr().err
    assert (arch / "chain.jsonl").read_bytes() == before  # nothing to block the baseline


def test_a_bad_approval_line_is_superseded_by_a_signed_revocation(signed, arch, capsys):
    from audit.core.signing import load_signing_key, sshsig_sign

    assert approve(arch, "1", signed["alice"]) == 0
    a = Archive(arch)
    key = load_signing_key(signed["mallory"])
    name = a.entries()[1].name
    with a.locked("forgery"):  # well-formed and linked, signed by a key not on the list
        a.append({"kind": "approval", "entry": name,
                  "manifest_sha256": a.entry_record(name)["manifest_sha256"],
                  "results_sha256": a.manifest_files(name)["results.json"],
                  "signer": {"identity": "mallory@example.org",
                             "fingerprint": key.public.fingerprint, "key": key.public.openssh},
                  "at": "2026-12-16T00:00:00Z", "note": None},
                 sign=lambda m: sshsig_sign(key, m))
    rc, said = _baseline_of(signed, arch, capsys)
    assert rc == status_codes.INPUT_ERROR and "signed by key" in said
    assert main(["archive", "revoke", str(arch), "2", "--key", str(signed["alice"]),
                 "--note", "not ours"]) == 0
    assert lines(arch)[-1]["revokes"] == 5
    assert _baseline_of(signed, arch, capsys)[1] == a.entries()[0].name
    assert main(["archive", "verify", str(arch)]) == 0


def test_revoke_names_an_entry_as_approve_does(signed, arch):
    from reports.approvals import approval_state

    names = [e.name for e in Archive(arch).entries()]
    assert approve(arch, "1", signed["alice"]) == 0  # log line 4
    assert approve(arch, "2", signed["alice"]) == 0  # log line 5
    # "1" is entry 1 (not log line 1, which is no approval): its approval is revoked.
    assert main(["archive", "revoke", str(arch), "1", "--key", str(signed["alice"])]) == 0
    assert lines(arch)[-1]["revokes"] == 4 and lines(arch)[-1]["entry"] == names[0]
    assert approval_state(Archive(arch)).entry == names[1]
    assert main(["archive", "revoke", str(arch), "1", "--key",
                 str(signed["alice"])]) == status_codes.INPUT_ERROR  # nothing left to revoke


def test_attestations_are_bounded_and_typed(signed, tmp_path, tiny_model_file, capsys):
    from audit.core.signing import dsse_sign, load_signing_key
    from reports.attestation import PAYLOAD_TYPE, PREDICATE_TYPE, STATEMENT_TYPE

    verify = ["attest", "verify", str(tiny_model_file), "--attestation",
              str(tmp_path / "a.json"), "--allowed-signers", str(signed["signers"])]
    env = {"payload": "", "payloadType": PAYLOAD_TYPE,
           "signatures": [{"keyid": "", "sig": "AAAA"}] * 100_000}
    (tmp_path / "a.json").write_text(json.dumps(env))
    capsys.readouterr()
    assert main(verify) == status_codes.INPUT_ERROR
    assert "more than an attestation holds" in capsys.readouterr().err
    env["signatures"] = env["signatures"][:17]
    (tmp_path / "a.json").write_text(json.dumps(env))
    assert main(verify) == status_codes.INPUT_ERROR
    assert "17 signatures (16 at most)" in capsys.readouterr().err
    (tmp_path / "a.json").write_text("[" * 50_000 + "]" * 50_000)
    assert main(verify) == status_codes.INPUT_ERROR
    # A validly signed Statement whose gate is a string: not verified, never exit 3.
    from audit.core.provenance import sha256_file

    st = {"_type": STATEMENT_TYPE, "predicateType": PREDICATE_TYPE,
          "subject": [{"name": "m", "digest": {"sha256": sha256_file(tiny_model_file)}}],
          "predicate": {"gate": "pass"}}
    envelope = dsse_sign(load_signing_key(signed["alice"]), PAYLOAD_TYPE,
                         json.dumps(st).encode())
    (tmp_path / "a.json").write_text(json.dumps(envelope))
    assert main(verify) == status_codes.GATE_FAILED
    assert "not a waste-audit Statement" in capsys.readouterr().out


def test_attest_hashes_the_model_again_and_verify_takes_only_a_model(signed, tmp_path,
                                                                     tiny_model_file, capsys):
    """Issue 42: an attestation is bound to the model file audited, hashed again; a
    results.json given as MODEL is not 'this exact file was audited'."""
    out = tmp_path / "o"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(signed["data"]),
                 "--out", str(out), *FAST]) == 0
    results = out / "results.json"
    other = tmp_path / "other.keras"
    other.write_bytes(tiny_model_file.read_bytes() + b"\0")
    capsys.readouterr()
    assert main(["attest", str(results), "--key", str(signed["alice"]), "--model",
                 str(other)]) == status_codes.INPUT_ERROR
    assert "another model" in capsys.readouterr().err
    doc = json.loads(results.read_text())
    doc["model"]["path"] = str(tmp_path / "gone.keras")
    results.write_text(json.dumps(doc))
    assert main(["attest", str(results), "--key", str(signed["alice"])]) == \
        status_codes.INPUT_ERROR
    assert "is not there to hash" in capsys.readouterr().err
    assert main(["attest", str(results), "--key", str(signed["alice"]), "--model",
                 str(tiny_model_file)]) == 0
    att = out / "attestation.intoto.json"
    verify = ["attest", "verify", str(results), "--attestation", str(att),
              "--allowed-signers", str(signed["signers"])]
    capsys.readouterr()
    assert main(verify) == status_codes.GATE_FAILED  # results.json is no model
    assert "does not cover this file" in capsys.readouterr().out
    verify[2] = str(tiny_model_file)
    assert main(verify) == 0
