"""Who may talk on the bus: per-run identities (mutual TLS) and the access rules (zenoh ACL).

`comdrive up` makes, for every run, a private CA and one certificate per service (subject CN
``comdrive-<service>.<vehicle>``, :func:`common_name`), signs them, and throws the CA's key
away: no one, not even the launcher, can issue another identity for the run. Every session
of the run speaks TLS only, with ``enable_mtls``: a peer without a certificate from the run's
CA cannot open a link at all. On top, every session enforces the same access-control config
(:func:`access_control`, ``default_permission: "deny"``): each service may publish, answer
queries and declare liveliness only under its own keys of its own vehicle (:data:`PUBLISHES`),
so a compromised style host can never send a control. Everything is zenoh's own mechanism
(rustls, zenoh's ACL interceptor); nothing here is a protocol of ours.

The files live in ``<run dir>/bus/`` (0700; keys 0600). Evidence and the rules in words:
docs/design/bus.md, "Trust on the bus".
"""

from __future__ import annotations

import dataclasses
import datetime
import ipaddress
import json
import os
from collections.abc import Iterable
from pathlib import Path

from services.common import keyexprs

#: What each role may publish (put), answer (queryable/reply): topic names of the registry.
#: The launcher and the viewer publish nothing; every role may subscribe and query.
PUBLISHES: dict[str, tuple[str, ...]] = {
    "sim": ("sim/scene", "sim/camera", "sim/episode", "sim/camera_latest"),
    "planner": ("planner/control", "planner/plan", "planner/weights"),
    "style": ("style/decision", "style/weights", "style/status"),
    "viz": (),
    "passenger": ("passenger/preference",),  # `comdrive prefer`, with the run's passenger identity
    "launcher": (),
    "monitor": (),  # read-only tools that watch a run (benchmarks, a soak's tally)
}

#: Roles that declare a liveliness token (the launcher and monitors only watch).
ALIVE: tuple[str, ...] = ("sim", "planner", "style", "viz")

#: Certificates live one day: a run longer than that needs a new `comdrive up`.
VALID_FOR = datetime.timedelta(days=1)

_READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
_EVERY_KIND = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
               "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def common_name(role: str, vehicle: str) -> str:
    """The identity of ``role`` of ``vehicle`` in a certificate and in the ACL's subjects."""
    keyexprs.check_name("vehicle", vehicle)
    return f"comdrive-{role}.{vehicle}"


def _topic_key(topic: str, vehicle: str) -> str:
    service, name = topic.split("/")
    return keyexprs.key(vehicle, service, name)


def access_control(vehicles: str | Iterable[str], roles: Iterable[str] = tuple(PUBLISHES),
                   extra_keys: dict[str, Iterable[str]] | None = None) -> dict:
    """zenoh's ``access_control`` section: deny by default; each role of each vehicle (subject
    ``<vehicle>/<role>``, certificate CN :func:`common_name`) reads that vehicle's keys and
    publishes, answers and declares liveliness only under its own keys of that vehicle
    (:data:`PUBLISHES`, plus ``extra_keys[role]``: full keys, for benchmarks). The same section
    serves a run's peers and a deployment's router (deploy/zenoh-router-tls.json5)."""
    vehicles = [vehicles] if isinstance(vehicles, str) else list(vehicles)
    roles = list(roles)
    extra_keys = extra_keys or {}
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for vehicle in vehicles:
        prefix = f"comdrive/@v1/{vehicle}/**"
        ids = {role: f"{vehicle}/{role}" for role in roles}
        rules += [
            {"id": f"{vehicle}/read", "messages": _READ, "flows": ["ingress"], "permission": "allow",
             "key_exprs": [prefix]},
            # deliver what each one subscribed to or asked for (publications were checked on
            # ingress where they entered)
            {"id": f"{vehicle}/deliver", "messages": _EVERY_KIND, "flows": ["egress"], "permission": "allow",
             "key_exprs": [prefix]},
        ]
        policies.append({"id": f"{vehicle}/everyone-reads", "rules": [f"{vehicle}/read", f"{vehicle}/deliver"],
                         "subjects": list(ids.values())})
        for role in roles:
            own: list[str] = []
            keys = [_topic_key(t, vehicle) for t in PUBLISHES.get(role, ())] + list(extra_keys.get(role, ()))
            if keys:
                rules.append({"id": f"{ids[role]}-publish", "messages": ["put", "declare_queryable", "reply"],
                              "flows": ["ingress"], "permission": "allow", "key_exprs": keys})
                own.append(f"{ids[role]}-publish")
            if role in ALIVE:
                rules.append({"id": f"{ids[role]}-alive", "messages": ["liveliness_token"], "flows": ["ingress"],
                              "permission": "allow", "key_exprs": [keyexprs.alive_key(vehicle, role)]})
                own.append(f"{ids[role]}-alive")
            if own:
                policies.append({"id": ids[role], "rules": own, "subjects": [ids[role]]})
            subjects.append({"id": ids[role], "cert_common_names": [common_name(role, vehicle)]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


@dataclasses.dataclass(frozen=True)
class Identity:
    """One role's certificate and key (PEM files) and the run's CA certificate."""

    role: str
    vehicle: str
    ca: Path
    cert: Path
    key: Path
    access: dict  # the run's access_control section (the same in every session of the run)

    def zenoh_config(self, listen: Iterable[str] = (), connect: Iterable[str] = ()) -> dict:
        """A peer-mode zenoh config: TLS only, mutual authentication against the run's CA,
        this identity on both ends of each link, and the run's access rules."""
        tls = {"root_ca_certificate": str(self.ca),
               "listen_certificate": str(self.cert), "listen_private_key": str(self.key),
               "connect_certificate": str(self.cert), "connect_private_key": str(self.key),
               "enable_mtls": True, "verify_name_on_connect": True,
               "close_link_on_expiration": True}
        return {
            "mode": "peer",
            "listen": {"endpoints": list(listen)},
            "connect": {"endpoints": list(connect)},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"protocols": ["tls"], "tls": tls}},
            "adminspace": {"permissions": {"read": False, "write": False}},
            "access_control": self.access,
        }

    def write_config(self, path: Path, listen: Iterable[str] = (), connect: Iterable[str] = ()) -> Path:
        """:meth:`zenoh_config` as a JSON5 file (JSON is JSON5), mode 0600."""
        _write_private(path, json.dumps(self.zenoh_config(listen, connect), indent=1).encode())
        return path


def tls_endpoint(endpoint: str) -> str:
    """``tcp/HOST:PORT`` (or ``tls/…``) as the TLS endpoint on the same host and port."""
    proto, sep, address = endpoint.partition("/")
    if not sep or proto not in ("tcp", "tls"):
        raise ValueError(f"cannot secure endpoint {endpoint!r}: expected tcp/HOST:PORT or tls/HOST:PORT")
    return f"tls/{address}"




def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, data)
    finally:
        os.close(fd)


def make_identities(directory: Path, vehicle: str, roles: Iterable[str] = tuple(PUBLISHES),
                    hosts: Iterable[str] = ("localhost", "127.0.0.1", "::1"),
                    extra_keys: dict[str, Iterable[str]] | None = None) -> dict[str, Identity]:
    """A fresh CA and one certificate per role under ``directory`` (created 0700; keys 0600).

    EC P-256 keys; every certificate names ``hosts`` in its subjectAltName and serves both
    ends of a link (serverAuth and clientAuth), since peers listen and connect. The CA's key
    never leaves this function.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    keyexprs.check_name("vehicle", vehicle)
    roles = list(roles)
    access = access_control(vehicle, roles, extra_keys)
    directory = Path(directory)
    directory.mkdir(mode=0o700, parents=True, exist_ok=True)
    os.chmod(directory, 0o700)
    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + VALID_FOR

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"comdrive-run-ca.{vehicle}")])
    ca_cert = (
        x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
        .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                     key_encipherment=False, data_encipherment=False,
                                     key_agreement=False, key_cert_sign=True, crl_sign=True,
                                     encipher_only=False, decipher_only=False), critical=True)
        .sign(ca_key, hashes.SHA256())
    )
    ca_path = directory / "ca.pem"
    _write_private(ca_path, ca_cert.public_bytes(serialization.Encoding.PEM))
    os.chmod(ca_path, 0o644)

    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    out: dict[str, Identity] = {}
    for role in roles:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name(role, vehicle))]))
            .issuer_name(ca_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(start).not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.SubjectAlternativeName(names), critical=False)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        cert_path, key_path = directory / f"{role}.pem", directory / f"{role}-key.pem"
        _write_private(key_path, key.private_bytes(serialization.Encoding.PEM,
                                                   serialization.PrivateFormat.PKCS8,
                                                   serialization.NoEncryption()))
        _write_private(cert_path, cert.public_bytes(serialization.Encoding.PEM))
        out[role] = Identity(role, vehicle, ca_path, cert_path, key_path, access)
    return out
