"""The twin's verdicts, signed: an approval that proves itself wherever it travels.

    signer = VerdictSigner.from_dir(Path("certs"))      # the sim's identity: certs/sim.{key,pem}
    signer.sign(verdict)                                 # sets verdict.signature
    VerdictVerifier.from_file(Path("certs/ca.pem")).check(verdict)   # the signer's name, or SignatureError

The access control trusts a verdict because of who sent it on the link, so it holds only where
every hop checks certificates. A signature holds whatever carried the verdict: a zenoh router, a
bridge, a bus without access control, a recording. The twin signs with its identity's own key (the
certificate's ECDSA P-256 key, services/security.py) over a domain tag and the verdict serialised
without its signature, so every field is covered: the plan digest, the robot config, the issue
time, the validity, the reasons and the path it verified. A verifier holds only the deployment's CA:
the verdict carries the signer's certificate, which must be issued by that CA, valid when the verdict
was issued, and name the registry's producer of tsc/plan/verdict.

Python's protobuf serialises a message's known fields in field order, so a verdict parsed and
serialised again gives the bytes that were signed. A verifier built from an older schema keeps a
newer field as unknown and writes it last: the check fails closed, never open.
"""
from __future__ import annotations

import datetime
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import security

ALGORITHM = "ecdsa-p256-sha256"
DOMAIN = b"tsc-twin/plan-verdict/v1\x00"   # so a signature made for anything else is never a verdict's
SIGNERS = (topics.topic(topics.PLAN_VERDICT).producer,)   # who may sign a verdict: the registry's "sim"
CLOCK_SKEW_S = 5.0    # a verdict issued this far ahead of a checker's clock is still believed (hosts' clocks differ)
MAX_AGE_S = 60.0      # an approval holds at most this long (the actuator's --approval-max-age default)


class SignatureError(ValueError):
    """A verdict that is unsigned, or whose signature, certificate or signer does not hold."""


def signed_bytes(v: tsc.PlanVerdict) -> bytes:
    """What the signature covers: the domain tag and every field of the verdict but the signature."""
    bare = tsc.PlanVerdict()
    bare.CopyFrom(v)
    bare.ClearField("signature")
    return DOMAIN + bare.SerializeToString(deterministic=True)


class VerdictSigner:
    """Signs verdicts with one identity's key (its certificate goes with each signature)."""

    def __init__(self, identity: str, key: ec.EllipticCurvePrivateKey, certificate_der: bytes):
        self.identity, self._key, self._cert = identity, key, certificate_der

    @classmethod
    def from_dir(cls, tls_dir: Path, identity: str = SIGNERS[0]) -> "VerdictSigner":
        """The identity's key and certificate under tls_dir; IdentityError says what is wrong with them."""
        security.check_identity(Path(tls_dir), identity)
        key = serialization.load_pem_private_key((Path(tls_dir) / f"{identity}.key").read_bytes(), None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise security.IdentityError(f"identity {identity!r}: its key is not an ECDSA key; "
                                         "re-issue it with `python -m services.security certs`")
        cert = x509.load_pem_x509_certificate((Path(tls_dir) / f"{identity}.pem").read_bytes())
        return cls(identity, key, cert.public_bytes(serialization.Encoding.DER))

    def sign(self, v: tsc.PlanVerdict) -> tsc.PlanVerdict:
        """Sign `v` in place (any old signature replaced); returns it."""
        v.ClearField("signature")
        sig = self._key.sign(signed_bytes(v), ec.ECDSA(hashes.SHA256()))
        v.signature.CopyFrom(tsc.VerdictSignature(signer=self.identity, certificate_der=self._cert, signature=sig,
                                                  algorithm=ALGORITHM))
        return v


@dataclass(frozen=True)
class _Signer:
    name: str
    key: ec.EllipticCurvePublicKey
    not_before_ns: int
    not_after_ns: int


def _ns(t: datetime.datetime) -> int:
    return int(t.timestamp()) * 1_000_000_000


class VerdictVerifier:
    """Checks a verdict's signature against the deployment's CA. Certificates already checked are
    remembered (by their bytes), so a verdict costs one ECDSA verification."""

    def __init__(self, ca: x509.Certificate, signers: tuple[str, ...] = SIGNERS, source: str = "the CA"):
        self.ca, self.signers, self.source = ca, tuple(signers), source
        self._known: dict[bytes, _Signer] = {}

    @classmethod
    def from_file(cls, ca_pem: Path, signers: tuple[str, ...] = SIGNERS) -> "VerdictVerifier":
        try:
            pem = Path(ca_pem).read_bytes()
        except OSError as e:
            raise SignatureError(f"cannot read the CA certificate {ca_pem}: {e}") from None
        return cls.from_pem(pem, signers, str(ca_pem))

    @classmethod
    def from_pem(cls, pem: bytes, signers: tuple[str, ...] = SIGNERS, source: str = "the CA") -> "VerdictVerifier":
        try:
            ca = x509.load_pem_x509_certificate(pem)
        except ValueError as e:
            raise SignatureError(f"cannot read the CA certificate {source}: {e}") from None
        return cls(ca, signers, source)

    def check(self, v: tsc.PlanVerdict) -> str:
        """The signer's name if `v` is signed by a certificate of this CA for a signer, valid when it
        was issued; SignatureError saying what failed otherwise."""
        if not v.HasField("signature") or not v.signature.signature:
            raise SignatureError("unsigned: this deployment has a CA, and only a verdict the twin signed counts")
        s = v.signature
        if s.algorithm != ALGORITHM:
            raise SignatureError(f"signed with {s.algorithm or 'no algorithm'!r}, not {ALGORITHM}")
        signer = self._signer(s.certificate_der)
        if s.signer != signer.name:
            raise SignatureError(f"says it is signed by {s.signer!r}, its certificate names {signer.name!r}")
        if not signer.not_before_ns <= v.issued_unix_ns <= signer.not_after_ns:
            raise SignatureError(f"issued outside its signer's certificate's validity ({signer.name!r})")
        try:
            signer.key.verify(s.signature, signed_bytes(v), ec.ECDSA(hashes.SHA256()))
        except InvalidSignature:
            raise SignatureError(f"the signature by {signer.name!r} does not match the verdict "
                                 "(altered after it was signed)") from None
        return signer.name

    def _signer(self, der: bytes) -> _Signer:
        known = self._known.get(der)
        if known is not None:
            return known
        try:
            cert = x509.load_der_x509_certificate(der)
        except ValueError as e:
            raise SignatureError(f"its certificate does not parse ({e})") from None
        try:
            cert.verify_directly_issued_by(self.ca)
        except (ValueError, TypeError, InvalidSignature):
            raise SignatureError(f"its certificate is not issued by {self.source}") from None
        cn = cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)
        name = str(cn[0].value) if cn else ""
        if name not in self.signers:
            raise SignatureError(f"signed by {name or 'nobody'!r}, which may not approve plans "
                                 f"(only {', '.join(self.signers)})")
        key = cert.public_key()
        if not isinstance(key, ec.EllipticCurvePublicKey):
            raise SignatureError(f"{name!r}'s certificate holds no ECDSA key")
        known = _Signer(name, key, _ns(cert.not_valid_before_utc), _ns(cert.not_valid_after_utc))
        if len(self._known) < 64:   # a deployment has a signer or two; a flood of certificates is not kept
            self._known[der] = known
        return known
