"""Signatures a reviewer's ssh key makes and anyone can check: SSHSIG and DSSE.

Reviewers sign with the OpenSSH ed25519 keys they already use for git. Two formats:

- **SSHSIG** (OpenSSH's ``PROTOCOL.sshsig``, what ``ssh-keygen -Y sign`` and git's ssh
  signing write): used for archive approvals. A signature made here verifies with
  ``ssh-keygen -Y verify -n waste-audit`` and an ``allowed_signers`` file, and the other way
  round, so the archive's trust does not rest on this tool alone.
- **DSSE** envelopes (the in-toto / Sigstore format) around an in-toto Statement: used for
  audit attestations a deployment step checks.

Keys are read with the ``cryptography`` package (and ``bcrypt`` for passphrase-protected
OpenSSH keys), not by calling ``ssh-keygen``: it is on every platform the tool installs
on, signs in-process in well under a millisecond, and its errors can be told apart (a
wrong passphrase from a corrupt file) for the one-line messages below.

``allowed_signers`` uses ssh-keygen's format: ``principals [options] keytype key
[comment]`` per line; ``namespaces="..."`` is honoured, other options are ignored.
"""

from __future__ import annotations

import base64
import hashlib
import os
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

from audit.core.errors import AuditError

NAMESPACE = "waste-audit"
PASSPHRASE_ENV = "WASTE_AUDIT_KEY_PASSPHRASE"
_MAGIC = b"SSHSIG"
_KEY_TYPE = "ssh-ed25519"


class SigningError(AuditError):
    """A key, signature or allowed-signers file that cannot be used."""


def _string(data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + data


def _read_string(buf: bytes, at: int) -> tuple[bytes, int]:
    if at + 4 > len(buf):
        raise ValueError("truncated")
    (n,) = struct.unpack(">I", buf[at:at + 4])
    if at + 4 + n > len(buf):
        raise ValueError("truncated")
    return buf[at + 4:at + 4 + n], at + 4 + n


def public_blob(raw_public: bytes) -> bytes:
    """The SSH wire form of an ed25519 public key."""
    return _string(_KEY_TYPE.encode()) + _string(raw_public)


def fingerprint(blob: bytes) -> str:
    """OpenSSH's ``SHA256:...`` fingerprint of a public key blob."""
    return "SHA256:" + base64.b64encode(hashlib.sha256(blob).digest()).decode().rstrip("=")


@dataclass(frozen=True)
class PublicKey:
    blob: bytes  # SSH wire form

    @property
    def raw(self) -> bytes:
        kind, at = _read_string(self.blob, 0)
        key, _ = _read_string(self.blob, at)
        return key

    @property
    def fingerprint(self) -> str:
        return fingerprint(self.blob)

    @property
    def openssh(self) -> str:
        return f"{_KEY_TYPE} {base64.b64encode(self.blob).decode()}"

    def verify(self, signature: bytes, data: bytes) -> bool:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

        try:
            Ed25519PublicKey.from_public_bytes(self.raw).verify(signature, data)
            return True
        except (InvalidSignature, ValueError):
            return False


@dataclass(frozen=True)
class SigningKey:
    private: object  # cryptography's Ed25519PrivateKey
    path: str

    @property
    def public(self) -> PublicKey:
        from cryptography.hazmat.primitives import serialization

        raw = self.private.public_key().public_bytes(serialization.Encoding.Raw,
                                                     serialization.PublicFormat.Raw)
        return PublicKey(public_blob(raw))

    def sign_raw(self, data: bytes) -> bytes:
        return self.private.sign(data)


def _passphrase(path: Path) -> bytes | None:
    if os.environ.get(PASSPHRASE_ENV) is not None:
        return os.environ[PASSPHRASE_ENV].encode()
    if sys.stdin.isatty():
        import getpass

        return getpass.getpass(f"passphrase for {path}: ").encode()
    return None


def load_signing_key(path: str | os.PathLike) -> SigningKey:
    """An OpenSSH (or PEM) ed25519 private key; SigningError naming the file otherwise."""
    from cryptography.exceptions import UnsupportedAlgorithm
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise SigningError(f"key file {path} does not exist",
                           "make one with `ssh-keygen -t ed25519 -f KEYFILE`") from None
    except OSError as exc:
        raise SigningError(f"key file {path} cannot be read ({exc.strerror})",
                           "check the path and its permissions") from None
    if data.lstrip().startswith((b"ssh-", b"ecdsa-", b"sk-")):  # one line: a public key
        private = path.with_suffix("") if path.suffix == ".pub" else None
        raise SigningError(f"key file {path} is a public key; signing needs the private one",
                           f"pass {private}" if private else "pass the private key file, "
                           "e.g. ~/.ssh/id_ed25519 (not the .pub)")
    load = serialization.load_ssh_private_key if b"OPENSSH PRIVATE KEY" in data \
        else serialization.load_pem_private_key
    password = None
    for attempt in range(2):
        try:
            key = load(data, password)
            break
        except TypeError as exc:  # protected without a password, or the other way round
            if "not encrypted" in str(exc):
                password = None
                continue
            if attempt == 0:
                password = _passphrase(path)
                if password is not None:
                    continue
            raise SigningError(f"key file {path} is protected by a passphrase, and none was "
                               "given", f"set {PASSPHRASE_ENV}, or run on a terminal to be "
                               "asked for it") from None
        except ValueError:
            if password is not None:
                raise SigningError(f"key file {path}: wrong passphrase (or a damaged key)",
                                   f"check {PASSPHRASE_ENV}") from None
            raise SigningError(f"key file {path} is not an OpenSSH or PEM private key",
                               "pass the private key file (not the .pub), e.g. "
                               "~/.ssh/id_ed25519") from None
        except UnsupportedAlgorithm as exc:
            raise SigningError(f"key file {path} cannot be read ({exc})",
                               "pip install bcrypt (passphrase-protected OpenSSH keys need "
                               "it)") from None
    else:  # pragma: no cover - the loop breaks or raises
        raise SigningError(f"key file {path} cannot be read")
    if not isinstance(key, Ed25519PrivateKey):
        raise SigningError(f"key file {path} holds a {type(key).__name__.replace('PrivateKey', '')}"
                           " key; approvals and attestations are signed with ed25519 keys",
                           "make one with `ssh-keygen -t ed25519 -f KEYFILE`")
    return SigningKey(key, str(path))


# -- SSHSIG ---------------------------------------------------------------------------
def _signed_data(message: bytes, namespace: str) -> bytes:
    return (_MAGIC + _string(namespace.encode()) + _string(b"") + _string(b"sha512")
            + _string(hashlib.sha512(message).digest()))


def sshsig_sign(key: SigningKey, message: bytes, namespace: str = NAMESPACE) -> str:
    """An SSHSIG signature of ``message``, base64 of its binary form (one line)."""
    sig = key.sign_raw(_signed_data(message, namespace))
    blob = (_MAGIC + struct.pack(">I", 1) + _string(key.public.blob)
            + _string(namespace.encode()) + _string(b"") + _string(b"sha512")
            + _string(_string(_KEY_TYPE.encode()) + _string(sig)))
    return base64.b64encode(blob).decode()


def armor(signature_b64: str) -> str:
    """The ``-----BEGIN SSH SIGNATURE-----`` text ``ssh-keygen -Y verify -s`` reads."""
    body = "\n".join(signature_b64[i:i + 70] for i in range(0, len(signature_b64), 70))
    return f"-----BEGIN SSH SIGNATURE-----\n{body}\n-----END SSH SIGNATURE-----\n"


def sshsig_verify(signature_b64: str, message: bytes, namespace: str = NAMESPACE
                  ) -> PublicKey | None:
    """The public key whose valid SSHSIG signature of ``message`` this is, else None."""
    try:
        blob = base64.b64decode(signature_b64, validate=True)
        if not blob.startswith(_MAGIC) or struct.unpack(">I", blob[6:10])[0] != 1:
            return None
        pub, at = _read_string(blob, 10)
        ns, at = _read_string(blob, at)
        _, at = _read_string(blob, at)  # reserved
        alg, at = _read_string(blob, at)
        sig_blob, at = _read_string(blob, at)
        kind, k = _read_string(sig_blob, 0)
        raw_sig, _ = _read_string(sig_blob, k)
        pkind, _ = _read_string(pub, 0)
    except (ValueError, struct.error, TypeError):
        return None
    if ns.decode(errors="replace") != namespace or kind != _KEY_TYPE.encode() \
            or pkind != _KEY_TYPE.encode() or alg not in (b"sha512", b"sha256"):
        return None
    digest = hashlib.new(alg.decode(), message).digest()
    data = (_MAGIC + _string(namespace.encode()) + _string(b"") + _string(alg)
            + _string(digest))
    key = PublicKey(pub)
    return key if key.verify(raw_sig, data) else None


# -- allowed signers ------------------------------------------------------------------
@dataclass(frozen=True)
class Signer:
    identity: str  # the first principal
    key: PublicKey


def parse_allowed_signers(text: str, source: str = "allowed_signers") -> list[Signer]:
    """The ed25519 signers of an allowed_signers text (ssh-keygen's format); SigningError
    naming the line of one that does not parse."""
    import shlex

    out = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        try:
            tokens = shlex.split(line, comments=False, posix=True)
        except ValueError as exc:
            raise SigningError(f"{source} line {n} does not parse ({exc})",
                               "one signer per line: `name@example ssh-ed25519 AAAA...`") \
                from None
        kinds = [i for i, t in enumerate(tokens) if t.startswith(("ssh-", "ecdsa-", "sk-"))]
        if len(tokens) < 3 or not kinds or kinds[0] < 1 or kinds[0] + 1 >= len(tokens):
            raise SigningError(f"{source} line {n} does not parse: expected `principals "
                               "[options] keytype base64-key`", "one signer per line: "
                               "`name@example ssh-ed25519 AAAA...`")
        at = kinds[0]
        options = " ".join(tokens[1:at])
        if "cert-authority" in options:
            raise SigningError(f"{source} line {n}: cert-authority keys are not supported",
                               "list each reviewer's own key")
        if "namespaces=" in options:
            spaces = options.split("namespaces=", 1)[1].split()[0].strip('"').split(",")
            if NAMESPACE not in spaces:
                continue
        if tokens[at] != _KEY_TYPE:
            continue  # not an ed25519 key: this tool cannot check its signatures
        try:
            blob = base64.b64decode(tokens[at + 1], validate=True)
            kind, _ = _read_string(blob, 0)
            if kind != _KEY_TYPE.encode():
                raise ValueError("key type differs")
        except (ValueError, struct.error) as exc:
            raise SigningError(f"{source} line {n}: the key is not valid base64 of an "
                               f"ed25519 key ({exc})", "copy the key from the .pub file") \
                from None
        principal = tokens[0].split(",")[0]
        out.append(Signer(principal, PublicKey(blob)))
    return out


def read_allowed_signers(path: str | os.PathLike) -> tuple[list[Signer], str]:
    """(signers, text) of an allowed_signers file; SigningError naming it otherwise."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SigningError(f"allowed signers file {path} does not exist",
                           "pass the file that lists the reviewers' keys") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SigningError(f"allowed signers file {path} cannot be read ({exc})",
                           "pass a text file of `name ssh-ed25519 AAAA...` lines") from None
    signers = parse_allowed_signers(text, str(path))
    if not signers:
        raise SigningError(f"allowed signers file {path} lists no ed25519 key",
                           "add a line `name@example ssh-ed25519 AAAA...` per reviewer")
    return signers, text


def signer_of(key: PublicKey, signers: list[Signer]) -> Signer | None:
    return next((s for s in signers if s.key.blob == key.blob), None)


# -- DSSE -----------------------------------------------------------------------------
def pae(payload_type: str, payload: bytes) -> bytes:
    """DSSE's pre-authentication encoding of (type, body)."""
    t = payload_type.encode()
    return b"DSSEv1 %d %s %d %s" % (len(t), t, len(payload), payload)


def dsse_sign(key: SigningKey, payload_type: str, payload: bytes) -> dict:
    """A DSSE envelope of ``payload`` signed with ``key`` (keyid: its fingerprint)."""
    sig = key.sign_raw(pae(payload_type, payload))
    return {"payloadType": payload_type, "payload": base64.b64encode(payload).decode(),
            "signatures": [{"keyid": key.public.fingerprint,
                            "sig": base64.b64encode(sig).decode()}]}


def dsse_verify(envelope: dict, signers: list[Signer]) -> tuple[bytes, Signer] | None:
    """(payload, the allowed signer) of an envelope one of ``signers`` signed, else None."""
    try:
        payload = base64.b64decode(envelope["payload"], validate=True)
        data = pae(str(envelope["payloadType"]), payload)
        for entry in envelope["signatures"]:
            sig = base64.b64decode(entry["sig"], validate=True)
            for s in signers:
                if s.key.verify(sig, data):
                    return payload, s
    except (KeyError, TypeError, ValueError, AttributeError):
        return None
    return None
