"""Identity and authorization on the bus: one CA per deployment, one certificate per service
identity, and Zenoh access control generated from the topic registry.

    python -m services.security certs DIR            # CA + a key/cert per identity (keys 0600)
    python -m services.security acl                  # the access-control rules, as JSON

The certificate's common name is the identity, and the identity is the service's name in
schemas/topics.py (plus `operator`, a person at a console). Transport is TLS with mutual
authentication: a process whose certificate the CA did not sign never completes a handshake.
Authorization is deny by default and is derived, never written by hand: whoever the registry
names as a key's producer may put it, a queryable's server may declare and answer it, its
clients may query it, and everyone authenticated may subscribe. Every node runs the same rules
and checks them on ingress, where it knows the sender's certificate: a put from an identity the
rules don't allow is dropped by every receiver.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from pathlib import Path

from schemas import topics

OPERATOR = topics.PEOPLE[0]   # a person's console (python -m services.operator): releases e-stops
EVERYONE = "any"        # the registry's producer for keys anyone may put (e-stop, logs)
PER_IDENTITY = (topics.LOG, topics.CLOCK)   # families with one key per identity: `tsc/log/<name>`, ...


def identities() -> list[str]:
    """Every identity the registry knows: its services (the optional ones too), the people at consoles,
    the tools a person runs (the replay), and the routers that forward between them."""
    return (topics.services_named() + list(topics.OPTIONAL) + list(topics.PEOPLE) + list(topics.TOOLS)
            + list(topics.FORWARDERS))


# ---- certificates ------------------------------------------------------------------------

def _write(path: Path, data: bytes, mode: int) -> None:
    # Create with the final mode: a key must never exist world-readable, not even for a moment.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)


def make_certs(out: Path, names: list[str] | None = None, days: int = 365, ca_name: str = "tsc-twin CA") -> list[str]:
    """A CA (ca.pem, ca.key) and `<name>.pem`/`<name>.key` per identity under `out`. Keys are 0600.

    An existing CA in `out` is reused, so adding an identity later needs no re-issue of the others.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    out.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.timezone.utc)
    valid = dict(not_valid_before=now - datetime.timedelta(minutes=5), not_valid_after=now + datetime.timedelta(days=days))

    def pem_key(k) -> bytes:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                               serialization.NoEncryption())

    ca_key_path, ca_path = out / "ca.key", out / "ca.pem"
    if ca_key_path.exists() and ca_path.exists():
        ca_key = serialization.load_pem_private_key(ca_key_path.read_bytes(), None)
        ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
    else:
        ca_key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, ca_name)])
        ca = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(ca_key.public_key())
              .serial_number(x509.random_serial_number()).not_valid_before(valid["not_valid_before"])
              .not_valid_after(valid["not_valid_after"])
              .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
              .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                           content_commitment=False, key_encipherment=False, data_encipherment=False,
                                           key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
              .sign(ca_key, hashes.SHA256()))
        _write(ca_key_path, pem_key(ca_key), 0o600)
        _write(ca_path, ca.public_bytes(serialization.Encoding.PEM), 0o644)
    names = names or identities()
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(valid["not_valid_before"]).not_valid_after(valid["not_valid_after"])
                # Peers connect to each other by address; the name in the SAN is the identity, and
                # zenoh checks the chain (verify_name_on_connect off), not a host name.
                .add_extension(x509.SubjectAlternativeName([x509.DNSName(name), x509.DNSName("localhost")]),
                               critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write(out / f"{name}.key", pem_key(key), 0o600)
        _write(out / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM), 0o644)
    return names


class IdentityError(RuntimeError):
    """The identity's files are missing, unreadable, too open, expired or not signed by the CA."""


def check_identity(tls_dir: Path, name: str) -> None:
    """Fail before opening a session, with the reason, rather than let zenoh retry a handshake forever."""
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature

    paths = {"CA certificate": tls_dir / "ca.pem", "certificate": tls_dir / f"{name}.pem",
             "private key": tls_dir / f"{name}.key"}
    for what, p in paths.items():
        if not p.is_file():
            raise IdentityError(f"identity {name!r}: no {what} at {p} (make one with `python -m services.security "
                                f"certs {tls_dir} --identity {name}`)")
    mode = paths["private key"].stat().st_mode & 0o777
    if mode & 0o077:
        raise IdentityError(f"identity {name!r}: {paths['private key']} is readable by others (mode {mode:o}); "
                            f"chmod 600 it")
    ca = x509.load_pem_x509_certificate(paths["CA certificate"].read_bytes())
    cert = x509.load_pem_x509_certificate(paths["certificate"].read_bytes())
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature) as e:
        raise IdentityError(f"identity {name!r}: {paths['certificate']} is not signed by {paths['CA certificate']} "
                            f"({e or type(e).__name__})") from None
    cn = cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)
    if not cn or cn[0].value != name:
        raise IdentityError(f"identity {name!r}: {paths['certificate']} names {cn[0].value if cn else 'nobody'!r}")
    now = datetime.datetime.now(datetime.timezone.utc)
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise IdentityError(f"identity {name!r}: {paths['certificate']} is valid only "
                            f"{cert.not_valid_before_utc:%Y-%m-%d} to {cert.not_valid_after_utc:%Y-%m-%d}")


def tls_config(tls_dir: Path, name: str) -> dict:
    """zenoh's transport/link/tls section for one identity: the same cert listening and connecting."""
    d = Path(tls_dir).resolve()
    key, cert = str(d / f"{name}.key"), str(d / f"{name}.pem")
    return {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
            "listen_private_key": key, "listen_certificate": cert,
            "connect_private_key": key, "connect_certificate": cert,
            # Peers dial addresses, not names; the chain to our CA is what authenticates them.
            "verify_name_on_connect": False}


# ---- authorization -----------------------------------------------------------------------

def access_control() -> dict:
    """Zenoh `access_control`, deny by default, from the registry's producers, servers and clients.

    Rules act on ingress, where the sender's certificate is known; egress is open (every node
    runs the same rules, so a message that may not be sent is dropped where it arrives), except
    for queries, which go only to the queryable's registered server.
    """
    everyone = identities()
    rules, subjects, policies = [], {}, []

    def subject(names: list[str]) -> str:
        sid = "+".join(names) if names != everyone else "everyone"
        subjects.setdefault(sid, {"id": sid, "cert_common_names": list(names)})
        return sid

    def allow(rule_id: str, messages: list[str], keys: list[str], names: list[str], flow: str = "ingress") -> None:
        rules.append({"id": rule_id, "messages": messages, "flows": [flow], "permission": "allow",
                      "key_exprs": keys})
        policies.append({"rules": [rule_id], "subjects": [subject(names)]})

    for t in topics.TOPICS:
        if t.key in PER_IDENTITY:  # each identity writes only its own key of the family (its log, its clock)
            for name in everyone:
                key = t.key.replace("*", name)
                allow(f"put {key}", ["put"], [key], [name])
            continue
        writers = everyone if t.producer == EVERYONE else [t.producer]
        allow(f"put {t.key}", ["put", "delete"], [t.key], writers)
    # The replay's own root, and nothing else: a recording replayed beside the live system
    # (`--prefix replay`) is read as what it is, never as the robot's sensors or a plan.
    allow(f"put {topics.REPLAY_ROOT}/**", ["put", "delete"], [f"{topics.REPLAY_ROOT}/**"], ["replay"])
    for s in topics.SERVICES:
        allow(f"serve {s.key}", ["declare_queryable", "reply"], [s.key], [s.server])
        allow(f"query {s.key}", ["query"], [s.key], everyone if EVERYONE in s.clients else list(s.clients))
        # A request goes only to the server: an impostor's queryable never even sees it.
        allow(f"ask {s.key}", ["query"], [s.key], [s.server], flow="egress")
    for name in everyone:  # a liveliness token says "I am <name>": only <name> may hold it
        allow(f"alive {name}", ["liveliness_token"], [f"{topics.ALIVE}/{name}"], [name])
    # `tsc/**` does not reach the verbatim `@alive` chunk: the liveliness keys are named as well, and
    # so is the replay's root, whose streams anyone may watch as they may watch the live ones.
    allow("observe", ["declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"],
          [topics.ALL, f"{topics.REPLAY_ROOT}/**", f"{topics.ALIVE}/**"], everyone)
    # A router forwards everyone's messages and queries, both ways: it checked each sender on its own
    # ingress. What it passes on is believed as far as the link goes; a plan's approval, only signed.
    allow("forward", ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable",
                      "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"],
          ["**", f"{topics.ALIVE}/**"], list(topics.FORWARDERS))
    allow("forward out", ["query"], ["**"], list(topics.FORWARDERS), flow="egress")
    rules.append({"id": "egress", "messages": ["put", "delete", "declare_subscriber", "reply",
                                               "declare_queryable", "liveliness_token", "liveliness_query",
                                               "declare_liveliness_subscriber"],
                  "flows": ["egress"], "permission": "allow", "key_exprs": ["**", f"{topics.ALIVE}/**"]})
    subjects.setdefault("anyone", {"id": "anyone"})
    policies.append({"rules": ["egress"], "subjects": ["anyone"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": list(subjects.values()),
            "policies": policies}


# ---- command line ------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.security", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("certs", help="create a CA (or reuse the one in DIR) and a key + certificate per identity")
    c.add_argument("dir", type=Path)
    c.add_argument("--identity", action="append", metavar="NAME",
                   help=f"only these identities (repeatable; default every one: {', '.join(identities())})")
    c.add_argument("--days", type=int, default=365, help="validity in days (default %(default)s)")
    sub.add_parser("acl", help="print the access-control rules generated from the registry, as JSON")
    return p


def main(args: argparse.Namespace) -> int:
    if args.command == "certs":
        names = make_certs(args.dir, args.identity, args.days)
        print(f"security: CA and {len(names)} identities in {args.dir}: {', '.join(names)} (keys 0600)")
    else:
        json.dump(access_control(), sys.stdout, indent=1)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
