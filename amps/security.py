"""A study's security material: its certificate authority, host certificates, credentials, the
access-control rules, and the Zenoh configuration of every role on every host.

The model (see docs/deploy.md):

- **TLS with the study's own CA.** `create_ca` makes a CA (a key and a self-signed certificate
  with ``CA:TRUE``); `issue_host_certificate` gives every host a key and a certificate signed by
  it, naming the host's address in subjectAltName, for both server and client use. The router
  asks for a client certificate (mutual TLS), so a session must come from a host of the study.
  A lone self-signed certificate used as its own root is rejected by Zenoh's TLS stack (rustls
  refuses a CA certificate as an end entity), which is why there are two levels.
  Keys (EC P-256) and certificates (signed with ECDSA SHA-256) are made with the
  ``cryptography`` package, so no ``openssl`` command is needed.
- **User and password per role instance.** Each service signs in to the router as its own user
  (``robot.<id>``, ``sim.<name>``, ``teacher.<name>``, ``trainer.<name>``,
  ``recorder.recorder``, ``launcher.launcher``); the router keeps the dictionary.
- **Access control at the router**, generated from the study: default deny; every user may
  receive anything of its study and subscribe to it; what a user may *send* is confined to its
  role: a robot publishes only under ``robot/<its id>/`` and asks only its own sim slot; only
  teachers publish under ``teacher/``, so only they can label; only the sim declares and answers
  ``sim/`` queries, so only it can answer a step. With mutual TLS each user is also bound to the
  host the study assigns it to (its certificate's common name).

Everything here is pure apart from `create_ca`, `issue_host_certificate` and the ``write_*``
functions, which write files, and `verify_certificate`, which reads them.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from ipaddress import ip_address
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from cryptography.x509.verification import PolicyBuilder, Store, VerificationError

from schemas.keys import Keys
from schemas.roles import ROLES as REGISTRY
from schemas.roles import Role, bus_role
from schemas.study import StudySpec

ROLES: tuple[Role, ...] = tuple(REGISTRY)
"""Every role (schemas/roles.py)."""

ROUTER_USER = "router"
"""The router's own user name (it needs one to sign in to other routers, should a lab chain
them)."""

DEFAULT_PORT = 7447
CERT_DAYS = 825
"""Validity of host certificates (the CA gets twice as long)."""

ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
]
"""Every message kind Zenoh 1.x access control filters."""


class SecurityError(RuntimeError):
    """Security material that cannot be made or does not check out; the message says why."""


# -- principals ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Principal:
    """One session that signs in to the study's router."""

    role: Role
    """What it does in the study."""
    name: str
    """Its name on the bus: the robot's id, the teacher's or trainer's name, 'sim', ..."""
    host: str | None = None
    """The host the study places it on (its certificate's common name), if known."""

    @property
    def user(self) -> str:
        """Its user name at the router: ``<role>.<name>``."""
        return f"{self.role}.{self.name}"


def study_principals(spec: StudySpec, placement: dict[str, str] | None = None) -> list[Principal]:
    """Every session a study runs, in a stable order.

    `placement` maps a principal's user name to the host it runs on (see `amps.hosts.place`);
    without it no principal is bound to a host.
    """
    where = placement or {}
    found = [Principal(role, name) for role in ROLES for name in instances(spec, role)]
    return [Principal(p.role, p.name, where.get(p.user)) for p in found]


def instances(spec: StudySpec, role: Role) -> list[str]:
    """The names of the study's sessions of `role`: the role's own name, the teacher's and
    the trainer's as the study names them (when it has one), each robot's id."""
    fixed = REGISTRY[role].name
    if fixed is not None:
        return [fixed]
    if role == "teacher":
        return [] if spec.teacher is None else [spec.teacher.name]
    if role == "trainer":
        return [spec.trainer.name] if spec.needs_trainer else []
    return [run.robot for run in spec.robot_runs()]


# -- access control -----------------------------------------------------------------------------


def _ingress(rule_id: str, messages: Sequence[str], key_exprs: Iterable[str]) -> dict[str, Any]:
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": ["ingress"],
        "messages": list(messages),
        "key_exprs": list(key_exprs),
    }


def role_ingress(keys: Keys, principal: Principal) -> list[tuple[list[str], list[str]]]:
    """What a principal may send to the router: (message kinds, key expressions) pairs."""
    root = keys.root
    name = principal.name
    common: list[tuple[list[str], list[str]]] = [
        (["declare_subscriber"], [keys.everything]),
        (["liveliness_token"], [keys.alive(bus_role(principal.role), name)]),
        (["liveliness_query", "declare_liveliness_subscriber"], [f"{root}/alive/**"]),
        (["put"], [keys.errors(name)]),
    ]
    own: list[tuple[list[str], list[str]]]
    if principal.role == "robot":
        own = [
            (["put", "delete"], [f"{root}/robot/{name}/**"]),
            (["query"], [f"{root}/sim/{name}/**", keys.receipt("*", name)]),
        ]
    elif principal.role == "sim":
        own = [(["declare_queryable", "reply"], [f"{root}/sim/**"])]
    elif principal.role == "teacher":
        own = [
            (["put", "delete"], [f"{root}/teacher/{name}/**"]),
            # a teacher that is away releases a robot's attention request on the robot's key
            (["put"], [keys.attention_release("*")]),
            # the oracle reads the true model; a person's console shows the robots' states
            (["query"], [f"{root}/sim/*/model", f"{root}/sim/*/render"]),
            (["declare_queryable", "reply"], [f"{root}/teacher/{name}/**"]),
        ]
    elif principal.role == "trainer":
        own = [
            (["put", "delete"], [f"{root}/trainer/{name}/**"]),
            (["query"], [f"{root}/teacher/**"]),
        ]
    else:  # recorder, launcher: they listen, ask teachers for their policies, give receipts
        own = [
            (["query"], [f"{root}/teacher/**"]),
            (["declare_queryable", "reply"], [keys.receipt(name, "**")]),
        ]
    return common + own


def acl_config(
    spec: StudySpec, principals: Sequence[Principal], bind_hosts: bool = False
) -> dict[str, Any]:
    """The router's ``access_control`` section for a study (default deny).

    Every principal may receive anything of its study (egress), and send only what its role
    needs (`role_ingress`). With `bind_hosts` (mutual TLS), a principal placed on a host must
    also come with that host's certificate.
    """
    keys = Keys(spec.study.id)
    rules: list[dict[str, Any]] = [
        {
            "id": "receive-study",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ALL_MESSAGES,
            "key_exprs": [keys.everything],
        }
    ]
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for p in principals:
        rule_ids = ["receive-study"]
        for i, (messages, key_exprs) in enumerate(role_ingress(keys, p)):
            rule_id = f"{p.user}/{i}"
            rules.append(_ingress(rule_id, messages, key_exprs))
            rule_ids.append(rule_id)
        subject: dict[str, Any] = {"id": p.user, "usernames": [p.user]}
        if bind_hosts and p.host is not None:
            subject["cert_common_names"] = [p.host]
        subjects.append(subject)
        policies.append({"id": p.user, "rules": rule_ids, "subjects": [p.user]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# -- credentials --------------------------------------------------------------------------------


def new_credentials(principals: Iterable[Principal]) -> dict[str, str]:
    """A fresh random password for every principal, and for the router."""
    users = [ROUTER_USER, *(p.user for p in principals)]
    return {user: secrets.token_urlsafe(24) for user in users}


def credentials_text(credentials: dict[str, str]) -> str:
    """The router's dictionary file: one ``user:password`` a line."""
    for user in credentials:
        if ":" in user or "\n" in user:
            raise SecurityError(f"user name {user!r} cannot go in a dictionary file")
    return "".join(f"{u}:{p}\n" for u, p in credentials.items() if u != ROUTER_USER)


def read_credentials(path: Path) -> dict[str, str]:
    """Read a dictionary file written by `write_credentials`."""
    found = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.strip():
            user, _, password = line.partition(":")
            found[user] = password
    return found


def _write_private(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as out:
        out.write(text)
    path.chmod(0o600)


def write_credentials(path: Path, credentials: dict[str, str]) -> None:
    """Write the router's dictionary file, readable by its owner only."""
    _write_private(path, credentials_text(credentials))


# -- certificates (openssl) ---------------------------------------------------------------------


@dataclass(frozen=True)
class CertificateAuthority:
    """A study's CA: its certificate (given to every host) and key (kept by whoever issues)."""

    certificate: Path
    key: Path


@dataclass(frozen=True)
class HostCertificate:
    """One host's key and CA-signed certificate."""

    host: str
    certificate: Path
    key: Path


def _new_key(path: Path) -> ec.EllipticCurvePrivateKey:
    """A new EC P-256 key, written to `path` (unencrypted PKCS #8 PEM, owner-only)."""
    key = ec.generate_private_key(ec.SECP256R1())
    pem = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    _write_private(path, pem.decode("ascii"))
    return key


def _load_key(path: Path) -> ec.EllipticCurvePrivateKey:
    key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise SecurityError(f"{path} is not an EC private key")
    return key


def _load_certificate(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except ValueError as exc:
        raise SecurityError(f"{path} is not a PEM certificate: {exc}") from None


def _sign(
    builder: x509.CertificateBuilder,
    key: ec.EllipticCurvePrivateKey,
    signer: ec.EllipticCurvePrivateKey,
    days: int,
    path: Path,
) -> None:
    """Finish `builder` (public key, random serial, validity from now for `days`), sign it
    with `signer` (ECDSA SHA-256) and write it to `path` as PEM."""
    now = datetime.now(UTC).replace(microsecond=0)
    certificate = (
        builder.public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(now)
        .not_valid_after(now + timedelta(days=days))
        .sign(signer, hashes.SHA256())
    )
    path.write_bytes(certificate.public_bytes(serialization.Encoding.PEM))


def _key_usage(
    digital_signature: bool = False,
    key_encipherment: bool = False,
    key_cert_sign: bool = False,
    crl_sign: bool = False,
) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=digital_signature,
        content_commitment=False,
        key_encipherment=key_encipherment,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=key_cert_sign,
        crl_sign=crl_sign,
        encipher_only=False,
        decipher_only=False,
    )


def create_ca(folder: Path, study_id: str, days: int = 2 * CERT_DAYS) -> CertificateAuthority:
    """Make the study's certificate authority in `folder` (ca.pem, ca-key.pem)."""
    folder.mkdir(parents=True, exist_ok=True)
    ca = CertificateAuthority(folder / "ca.pem", folder / "ca-key.pem")
    key = _new_key(ca.key)
    name = x509.Name(
        [
            x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"amps study {study_id}"),
            x509.NameAttribute(NameOID.COMMON_NAME, f"amps {study_id} CA"),
        ]
    )
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    builder = (
        x509.CertificateBuilder()
        .subject_name(name)
        .issuer_name(name)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski), critical=False
        )
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(key_cert_sign=True, crl_sign=True), critical=True)
        .add_extension(ski, critical=False)
    )
    _sign(builder, key, key, days, ca.certificate)
    return ca


def subject_alt_names(host: str, addresses: Iterable[str]) -> list[str]:
    """subjectAltName entries for a host: its name, and each address as IP or DNS."""
    names = [f"DNS:{host}"]
    for address in addresses:
        try:
            ip_address(address)
        except ValueError:
            entry = f"DNS:{address}"
        else:
            entry = f"IP:{address}"
        if entry not in names:
            names.append(entry)
    return names


def _general_name(entry: str) -> x509.GeneralName:
    kind, _, value = entry.partition(":")
    if kind == "IP":
        return x509.IPAddress(ip_address(value))
    return x509.DNSName(value)


def issue_host_certificate(
    ca: CertificateAuthority,
    folder: Path,
    host: str,
    addresses: Iterable[str],
    days: int = CERT_DAYS,
) -> HostCertificate:
    """A key and a certificate for `host`, signed by `ca`, valid for the host's name and
    addresses, for TLS servers and clients alike; its common name is the host's name."""
    folder.mkdir(parents=True, exist_ok=True)
    cert = HostCertificate(host, folder / "host.pem", folder / "host-key.pem")
    ca_certificate = _load_certificate(ca.certificate)
    ca_key = _load_key(ca.key)
    key = _new_key(cert.key)
    san = [_general_name(entry) for entry in subject_alt_names(host, addresses)]
    ca_ski = ca_certificate.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    builder = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, host)]))
        .issuer_name(ca_certificate.subject)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(digital_signature=True, key_encipherment=True), critical=True)
        .add_extension(
            x509.ExtendedKeyUsage(
                [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]
            ),
            critical=False,
        )
        .add_extension(x509.SubjectAlternativeName(san), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False
        )
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
    )
    _sign(builder, key, ca_key, days, cert.certificate)
    return cert


def verify_certificate(ca_certificate: Path, certificate: Path) -> None:
    """Raise SecurityError unless `certificate` chains to `ca_certificate` and is valid now for
    a TLS client (the RFC 5280 profile of ``cryptography.x509.verification``)."""
    try:
        roots = x509.load_pem_x509_certificates(ca_certificate.read_bytes())
    except ValueError as exc:
        raise SecurityError(f"{ca_certificate} holds no PEM certificate: {exc}") from None
    leaf = _load_certificate(certificate)
    verifier = PolicyBuilder().store(Store(roots)).build_client_verifier()
    try:
        verifier.verify(leaf, [])
    except VerificationError as exc:
        raise SecurityError(
            f"{certificate} does not check out against {ca_certificate}: {exc}"
        ) from None


# -- Zenoh configurations -----------------------------------------------------------------------


def endpoint(address: str, port: int = DEFAULT_PORT, tls: bool = True) -> str:
    """A Zenoh endpoint: ``tls/ADDRESS:PORT`` (or ``tcp/...``)."""
    return f"{'tls' if tls else 'tcp'}/{address}:{port}"


def _base(mode: str, listen: list[str], connect: list[str]) -> dict[str, Any]:
    return {
        "mode": mode,
        "connect": {"endpoints": connect},
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
    }


def router_config(
    listen: list[str],
    tls: HostCertificate | None = None,
    ca_certificate: Path | None = None,
    dictionary_file: Path | None = None,
    router_password: str | None = None,
    access_control: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The study router's Zenoh configuration (for `amps router` and zenohd alike)."""
    conf = _base("router", listen, [])
    transport: dict[str, Any] = {}
    if tls is not None:
        if ca_certificate is None:
            raise SecurityError("a TLS router needs the study's CA certificate")
        transport["link"] = {
            "protocols": ["tls"],
            "tls": {
                "root_ca_certificate": str(ca_certificate),
                "listen_certificate": str(tls.certificate),
                "listen_private_key": str(tls.key),
                "enable_mtls": True,
            },
        }
    if dictionary_file is not None:
        transport["auth"] = {
            "usrpwd": {
                "user": ROUTER_USER,
                "password": router_password or secrets.token_urlsafe(24),
                "dictionary_file": str(dictionary_file),
            }
        }
    if transport:
        conf["transport"] = transport
    if access_control is not None:
        conf["access_control"] = access_control
    return conf


def client_config(
    connect: list[str],
    tls: HostCertificate | None = None,
    ca_certificate: Path | None = None,
    user: str | None = None,
    password: str | None = None,
) -> dict[str, Any]:
    """One service's Zenoh configuration: a client of the study's router (so that all its
    traffic passes the router's access control), listening nowhere."""
    conf = _base("client", [], connect)
    transport: dict[str, Any] = {}
    if tls is not None:
        if ca_certificate is None:
            raise SecurityError("a TLS client needs the study's CA certificate")
        transport["link"] = {
            "tls": {
                "root_ca_certificate": str(ca_certificate),
                "connect_certificate": str(tls.certificate),
                "connect_private_key": str(tls.key),
                "enable_mtls": True,
            }
        }
    if user is not None:
        if password is None:
            raise SecurityError(f"user {user} needs a password")
        transport["auth"] = {"usrpwd": {"user": user, "password": password}}
    if transport:
        conf["transport"] = transport
    return conf


CONFIG_HEADER = (
    "// Generated by `{by}` for study {study}: {what}.\n"
    "// JSON5 (plain JSON is valid JSON5). Multicast scouting is off.\n"
)


def write_config(
    path: Path, conf: dict[str, Any], study: str, what: str, by: str = "amps security"
) -> Path:
    """Write a Zenoh configuration file; owner-only, since it may hold a password."""
    header = CONFIG_HEADER.format(by=by, study=study, what=what)
    _write_private(path, header + json.dumps(conf, indent=2) + "\n")
    return path


def copy_config(source: Path, path: Path) -> Path:
    """Copy a Zenoh configuration file to `path`, owner-only as the original (it may hold a
    password and name a private key)."""
    _write_private(path, source.read_text(encoding="utf-8"))
    return path
