"""Transport security: a CA and certificates, credentials with roles, and the zenoh configs
(TLS, username/password authentication, access control by role) of a secure coordinator and
of its clients.

`factory certs DIR` writes, for a test or a small deployment:

- `ca.crt`, `ca.key`: a private certificate authority (keep `ca.key` off every host);
- `router.crt`, `router.key`: the coordinator's server certificate (its host names and
  addresses as subject alternative names);
- `users.txt`: `user:password` lines (zenoh's dictionary file), `roles.json`: user -> roles;
- `coordinator.json5`: the coordinator's zenoh config (TLS listener, authentication, the ACL);
- `clients/<user>.json5`: each user's client config, self-contained (the CA to trust and its
  credentials inline; with `--mtls`, its own certificate and key too).

Roles (the ACL is default-deny; a user may hold several roles):

- `worker`: claim jobs, renew leases, submit results, fetch assets, declare liveliness tokens
  (never query or subscribe to them: a worker cannot list the fleet);
- `reader`: read status, progress events and the store;
- `admin`: everything under `factory/v1/` (status, store, cancelling a run).
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
import secrets
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from factory.errors import ConfigError
from factory.queue.keys import PREFIX

ROLES = ("worker", "reader", "admin")
DEFAULT_USERS = {"worker": ("worker",), "trainer": ("worker", "reader"), "reader": ("reader",), "admin": ("admin",)}
ALL_MESSAGES = ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query"]

# Per role, (messages, key expressions) it may use. Ingress is what a client sends to the
# coordinator's router, egress what the router sends back to it.
_R = f"{PREFIX}/*"
ROLE_RULES: dict[str, list[tuple[list[str], list[str], list[str]]]] = {
    "worker": [
        (["query"], ["ingress"], [f"{_R}/claim/*", f"{_R}/result/*", f"{_R}/asset/*"]),
        (["reply"], ["egress"], [f"{_R}/claim/*", f"{_R}/result/*", f"{_R}/asset/*"]),
        (["put"], ["ingress"], [f"{_R}/lease/*"]),
        # its liveliness tokens: zenoh checks the plain message types on a token's key when it
        # is declared, so those are allowed there; liveliness queries and subscribers are not,
        # so a worker cannot list the fleet's worker ids
        ([m for m in ALL_MESSAGES if m not in ("declare_liveliness_subscriber", "liveliness_query")], ["ingress", "egress"],
         [f"{_R}/alive/*/*"]),
    ],
    "reader": [
        (["query"], ["ingress"], [f"{_R}/status", f"{_R}/store/read/**"]),
        (["reply"], ["egress"], [f"{_R}/status", f"{_R}/store/read/**"]),
        (["declare_subscriber"], ["ingress"], [f"{_R}/events/**"]),
        (["put"], ["egress"], [f"{_R}/events/**"]),
    ],
    "admin": [
        (ALL_MESSAGES, ["ingress", "egress"], [f"{PREFIX}/**"]),
    ],
}


def acl_config(roles: dict[str, Sequence[str]]) -> dict:
    """zenoh's access_control section: default deny, each role's rules for its users."""
    unknown = sorted({r for rs in roles.values() for r in rs} - set(ROLES))
    if unknown:
        raise ConfigError("roles.json", "roles", f"unknown roles {unknown}; known: {list(ROLES)}")
    rules, subjects, policies = [], [], []
    for role in ROLES:
        users = sorted(u for u, rs in roles.items() if role in rs)
        if not users:
            continue
        ids = []
        for i, (messages, flows, key_exprs) in enumerate(ROLE_RULES[role]):
            ids.append(f"{role}-{i}")
            rules.append({"id": ids[-1], "permission": "allow", "flows": flows, "messages": messages, "key_exprs": key_exprs})
        subjects.append({"id": f"{role}s", "usernames": users})
        policies.append({"rules": ids, "subjects": [f"{role}s"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def read_roles(folder: Path) -> dict[str, tuple[str, ...]]:
    path = folder / "roles.json"
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(str(path), "roles", "missing: create the folder with `factory certs`") from exc
    except json.JSONDecodeError as exc:
        raise ConfigError(str(path), "roles", f"not JSON: {exc}") from exc
    if not isinstance(data, dict) or not all(isinstance(v, list) for v in data.values()):
        raise ConfigError(str(path), "roles", "expected {user: [role, ...]}")
    return {str(u): tuple(map(str, rs)) for u, rs in data.items()}


def router_config(folder: Path, *, mtls: bool = False) -> dict:
    """The coordinator's zenoh config from a `factory certs` folder (absolute paths)."""
    folder = folder.resolve()
    for name in ("ca.crt", "router.crt", "router.key", "users.txt"):
        if not (folder / name).is_file():
            raise ConfigError(str(folder / name), "secure", "missing: create the folder with `factory certs`")
    creds = json.loads((folder / "coordinator-credentials.json").read_text())
    tls = {"listen_certificate": str(folder / "router.crt"), "listen_private_key": str(folder / "router.key"),
           "root_ca_certificate": str(folder / "ca.crt"), "enable_mtls": mtls}
    return {
        "mode": "router",
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls, "tx": {"batch_size": 65535}},
                      "auth": {"usrpwd": {"user": creds["user"], "password": creds["password"],
                                          "dictionary_file": str(folder / "users.txt")}}},
        "access_control": acl_config(read_roles(folder)),
    }


def client_config(folder: Path, user: str, password: str, *, mtls: bool = False) -> dict:
    """A client's zenoh config, self-contained (the CA and, with mTLS, the client's certificate
    and key inline, base64): copy the one file to a worker host."""
    import base64

    def b64(name: str) -> str:
        return base64.b64encode((folder / name).read_bytes()).decode()

    tls: dict = {"root_ca_certificate_base64": b64("ca.crt")}
    if mtls:
        tls.update({"enable_mtls": True, "connect_certificate_base64": b64(f"clients/{user}.crt"),
                    "connect_private_key_base64": b64(f"clients/{user}.key")})
    return {"mode": "client", "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": tls}, "auth": {"usrpwd": {"user": user, "password": password}}}}


def _write_private(path: Path, data: bytes) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _name(cn: str):  # type: ignore[no-untyped-def]
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "physim factory"), x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _issue(cn: str, ca_key, ca_name, days: int, *, sans: Iterable[str] = (), ca: bool = False, server: bool = True):  # type: ignore[no-untyped-def]
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key = ec.generate_private_key(ec.SECP256R1())
    now = dt.datetime.now(dt.UTC)
    b = (x509.CertificateBuilder().subject_name(_name(cn)).issuer_name(ca_name or _name(cn)).public_key(key.public_key())
         .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
         .not_valid_after(now + dt.timedelta(days=days)))
    if ca:
        b = b.add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        b = b.add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                          key_encipherment=False, data_encipherment=False, key_agreement=False,
                                          encipher_only=False, decipher_only=False), critical=True)
    else:
        b = b.add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        usage = ExtendedKeyUsageOID.SERVER_AUTH if server else ExtendedKeyUsageOID.CLIENT_AUTH
        b = b.add_extension(x509.ExtendedKeyUsage([usage]), critical=False)
        names: list = []
        for s in sans:
            try:
                names.append(x509.IPAddress(ipaddress.ip_address(s)))
            except ValueError:
                names.append(x509.DNSName(s))
        if names:
            b = b.add_extension(x509.SubjectAlternativeName(names), critical=False)
    cert = b.sign(ca_key or key, hashes.SHA256())
    return key, cert


def _pem(key, cert) -> tuple[bytes, bytes]:  # type: ignore[no-untyped-def]
    from cryptography.hazmat.primitives import serialization

    return (key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()),
            cert.public_bytes(serialization.Encoding.PEM))


def parse_users(specs: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """`NAME:ROLE[+ROLE...]` -> {name: roles}."""
    out: dict[str, tuple[str, ...]] = {}
    for spec in specs:
        name, sep, roles = spec.partition(":")
        rs = tuple(r for r in roles.split("+") if r)
        if not sep or not name or not rs or any(r not in ROLES for r in rs) or not name.replace("-", "").replace("_", "").isalnum():
            raise ConfigError("<args>", "--user", f"{spec!r}: expected NAME:ROLE[+ROLE], roles from {list(ROLES)}")
        out[name] = rs
    return out


def make_certs(folder: Path, hosts: Sequence[str] = (), users: dict[str, tuple[str, ...]] | None = None, *,
               days: int = 365, mtls: bool = False) -> dict:
    """Write a CA, the coordinator's certificate, credentials and zenoh configs into folder."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "clients").mkdir(exist_ok=True)
    users = dict(DEFAULT_USERS if users is None else users)
    sans = list(dict.fromkeys(["localhost", "127.0.0.1", *hosts]))
    ca_key, ca_cert = _issue("physim factory CA", None, None, days, ca=True)
    key, cert = _issue(sans[-1] if hosts else "localhost", ca_key, ca_cert.subject, days, sans=sans)
    k, c = _pem(ca_key, ca_cert)
    _write_private(folder / "ca.key", k)
    (folder / "ca.crt").write_bytes(c)
    k, c = _pem(key, cert)
    _write_private(folder / "router.key", k)
    (folder / "router.crt").write_bytes(c)
    passwords = {u: secrets.token_urlsafe(18) for u in users}
    _write_private(folder / "users.txt", "".join(f"{u}:{p}\n" for u, p in passwords.items()).encode())
    (folder / "roles.json").write_text(json.dumps({u: list(rs) for u, rs in users.items()}, indent=2) + "\n")
    _write_private(folder / "coordinator-credentials.json",
                   json.dumps({"user": "coordinator", "password": secrets.token_urlsafe(18)}).encode())
    for u, p in passwords.items():
        if mtls:
            ck, cc = _issue(u, ca_key, ca_cert.subject, days, server=False)
            k, c = _pem(ck, cc)
            _write_private(folder / "clients" / f"{u}.key", k)
            (folder / "clients" / f"{u}.crt").write_bytes(c)
        _write_private(folder / "clients" / f"{u}.json5", json.dumps(client_config(folder, u, p, mtls=mtls), indent=2).encode())
    _write_private(folder / "coordinator.json5", json.dumps(router_config(folder, mtls=mtls), indent=2).encode())
    return {"folder": str(folder), "hosts": sans, "users": {u: list(rs) for u, rs in users.items()}, "mtls": mtls}


def is_loopback(endpoint: str) -> bool:
    """tcp/127.0.0.1:7447, tls/localhost:7447, tcp/[::1]:7447 -> True."""
    _, _, addr = endpoint.partition("/")
    host = addr.rsplit(":", 1)[0].strip("[]").split("#", 1)[0]
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_exposure(listen: Sequence[str], get: Callable[[str], Any], *, insecure: bool) -> None:
    """Refuse to serve a non-loopback endpoint unless it is TLS with credentials and the ACL on
    (or the operator said --insecure). `get(key)` reads the zenoh config (None when unset)."""
    exposed = [e for e in listen if not is_loopback(e)]
    if not exposed or insecure:
        return
    problems = []
    plain = [e for e in exposed if not e.startswith("tls/")]
    if plain:
        problems.append(f"no TLS ({', '.join(plain)})")
    if not get("transport/auth/usrpwd/dictionary_file"):
        problems.append("no credentials (transport/auth/usrpwd/dictionary_file)")
    if get("access_control/enabled") is not True:
        problems.append("no access control (access_control/enabled)")
    if problems:
        raise ConfigError("<args>", "--listen", f"{', '.join(exposed)} is reachable from other hosts with {'; '.join(problems)}: "
                          "use --secure DIR (made by `factory certs DIR`) or say --insecure")


def config_getter(conf: Any) -> Callable[[str], Any]:
    """A reader of a zenoh.Config (or None) for check_exposure."""
    def get(key: str) -> Any:
        if conf is None:
            return None
        try:
            return json.loads(conf.get_json(key))
        except Exception:  # noqa: BLE001 - unset or unknown key
            return None
    return get
