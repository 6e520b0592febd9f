"""A cell's certificates and the [zenoh] table of each of its roles (``ronaf certs``): a CA, one
certificate per role (common name ``<cell>-<role>``), mutual TLS on every link, and on the streamer
a default-deny access-control policy that lets each role do only its own part (docs/SECURITY.md).

Roles: ``streamer`` (ronaf serve: publishes setpoints and status, serves plan and run), ``robot``
(the robot controller's bridge, or ronaf sim: publishes the robot state, takes setpoints), ``ft``
(the F/T driver: publishes the wrench), ``tracker`` (the tracker driver: publishes the poses),
``operator`` (ronaf stream and the control: may start, pause, resume, stop, plan and run), ``sim``
(ronaf sim playing robot, F/T and tracker at once: for a simulated cell only).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from pathlib import Path

from ronaf.compensation.service.ros2.names import DEFAULT_SERVICES, ROS_TYPES, Ros2Settings, dds_type_name, qualify
from ronaf.compensation.service.wire import BODIES, key
from ronaf.models.errors import RonafValueError
from ronaf.models.io import atomic_write_bytes, atomic_write_text

ROLES = ("streamer", "robot", "ft", "tracker", "operator", "sim")
DAYS = 825  # certificate lifetime (the longest a TLS client accepts for a leaf certificate)


def common_name(cell: str, role: str) -> str:
    return f"{cell}-{role}"


def _pem_key(k) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def init_cell(d: str | Path, cell: str, hosts: tuple[str, ...] = (), force: bool = False) -> dict[str, Path]:
    """A CA and a certificate and key for each role, valid for localhost, 127.0.0.1 and ``hosts``
    (names or addresses of the hosts the streamer or a router listens on). Keys are written readable
    by their owner only. Refuses to overwrite an existing CA unless ``force``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key(cell)  # the cell name's rules
    d = Path(d)
    if (d / "ca.pem").exists() and not force:
        raise RonafValueError(f"{d / 'ca.pem'} exists: a cell's CA is made once (--force makes a new one, and every "
                              "certificate signed by the old one stops working)")
    d.mkdir(parents=True, exist_ok=True)
    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"{cell} ronaf CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=3650))
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    sans: list = [x509.DNSName("localhost"), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
    for h in hosts:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    out = {"ca": d / "ca.pem"}
    atomic_write_bytes(d / "ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    _write_secret(d / "ca-key.pem", _pem_key(ca_key))
    for role in ROLES:
        k = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name(cell, role))]))
                .issuer_name(ca_name).public_key(k.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=DAYS))
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        atomic_write_bytes(d / f"{role}.pem", cert.public_bytes(serialization.Encoding.PEM))
        _write_secret(d / f"{role}-key.pem", _pem_key(k))
        out[role] = d / f"{role}.pem"
    atomic_write_text(d / "cell.txt", f"{cell}\n")
    return out


def _write_secret(path: Path, data: bytes) -> None:
    atomic_write_bytes(path, data)
    os.chmod(path, 0o600)


# ------------------------------------------------------------------ what each role may do
def _ronaf_keys(cell: str) -> dict[str, list[str]]:
    return {"wrench": [key(cell, "ft", "wrench")], "poses": [key(cell, "tracker", b, "pose") for b in BODIES],
            "state": [key(cell, "robot", "state")], "setpoint": [key(cell, "robot", "setpoint")],
            "control": [key(cell, "control")], "status": [key(cell, "status"), key(cell, "map")],
            "queries": [key(cell, "plan"), key(cell, "run")]}


def _ros2_keys(s: Ros2Settings) -> dict[str, list[str]]:
    def k(role, body=None):
        topic = qualify(s.topics[role].format(body=body or ""), s.namespace)
        return f"{s.domain_id}/{topic[1:]}/{dds_type_name(ROS_TYPES[role])}/*"

    services = [f"{s.domain_id}/{qualify(s.topics.get(n, DEFAULT_SERVICES[n]), s.namespace)[1:]}/**" for n in DEFAULT_SERVICES]
    return {"wrench": [k("wrench")], "poses": [k("pose", b) for b in BODIES], "state": [k("joint_state")],
            "setpoint": [k("setpoint")], "status": [k("status"), k("burr"), k("map")], "services": services,
            "heartbeat": [k("heartbeat")]}


def access_policy(cell: str, ros2: Ros2Settings | None = None) -> dict:
    """The streamer's default-deny access control (zenoh's ``access_control`` table): every role
    of the cell may listen to status and subscribe; only ``ft`` publishes the wrench, ``tracker``
    the poses, ``robot`` the robot state (and only it receives setpoints), ``operator`` the control
    and the plan and run queries (and the Trigger services on ROS 2); the streamer's own
    certificate may do everything (another streamer or a router of the cell). Subjects are the
    certificates' common names."""
    keys = _ronaf_keys(cell)
    r2 = _ros2_keys(ros2) if ros2 is not None else {}

    def both(name):
        return keys.get(name, []) + r2.get(name, [])

    inputs = both("wrench") + both("poses") + both("state") + keys["control"] + r2.get("heartbeat", [])
    rules = [
        _rule("listen", ["declare_subscriber"], ["ingress"], [f"ronaf/{cell}/**"] + ([f"{ros2.domain_id}/**"] if ros2 else [])),
        _rule("hear status", ["put"], ["egress"], both("status")),
        _rule("see the inputs", ["declare_subscriber"], ["egress"], inputs),
        _rule("ft publishes", ["put"], ["ingress"], both("wrench")),
        _rule("tracker publishes", ["put"], ["ingress"], both("poses")),
        _rule("robot publishes", ["put"], ["ingress"], both("state")),
        _rule("robot takes setpoints", ["put"], ["egress"], both("setpoint")),
        _rule("operator controls", ["put"], ["ingress"], keys["control"] + r2.get("heartbeat", [])),
        _rule("operator queries", ["query"], ["ingress"], keys["queries"] + r2.get("services", [])),
        _rule("operator is answered", ["reply", "declare_queryable"], ["egress"], keys["queries"] + r2.get("services", [])),
        _rule("everything", ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                             "declare_liveliness_subscriber", "liveliness_query"], ["ingress", "egress"], ["**"]),
    ]
    if ros2 is not None:  # the ROS 2 graph: everyone's liveliness tokens, both ways
        rules.append(_rule("graph", ["liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
                           ["ingress", "egress"], [f"@ros2_lv/{ros2.domain_id}/**"]))
    cn = {r: [common_name(cell, r)] for r in ROLES}
    subjects = [{"id": r, "cert_common_names": cn[r]} for r in ROLES] + \
        [{"id": "cell", "cert_common_names": [common_name(cell, r) for r in ROLES]}]
    listen = ["listen", "hear status"] + (["graph"] if ros2 is not None else [])
    policies = [{"id": "cell", "rules": listen, "subjects": ["cell"]},
                {"id": "ft", "rules": ["ft publishes", "see the inputs"], "subjects": ["ft"]},
                {"id": "tracker", "rules": ["tracker publishes", "see the inputs"], "subjects": ["tracker"]},
                {"id": "robot", "rules": ["robot publishes", "robot takes setpoints", "see the inputs"], "subjects": ["robot"]},
                {"id": "operator", "rules": ["operator controls", "operator queries", "operator is answered", "see the inputs",
                                             "robot takes setpoints"], "subjects": ["operator"]},  # setpoints: stream's progress
                {"id": "streamer", "rules": ["everything"], "subjects": ["streamer"]},
                {"id": "sim", "rules": ["ft publishes", "tracker publishes", "robot publishes", "robot takes setpoints",
                                        "see the inputs"], "subjects": ["sim"]}]
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def _rule(rid: str, messages: list[str], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": rid, "messages": messages, "flows": flows, "permission": "allow", "key_exprs": key_exprs}


def role_table(d: str | Path, role: str, ros2: Ros2Settings | None = None) -> dict:
    """The [zenoh] table of ``role`` in the cell of directory ``d``: mutual TLS with the cell's CA
    and the role's certificate, both when listening and when connecting; on the streamer the
    access-control policy too."""
    d = Path(d).resolve()
    if role not in ROLES:
        raise RonafValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    for f in ("ca.pem", f"{role}.pem", f"{role}-key.pem", "cell.txt"):
        if not (d / f).is_file():
            raise RonafValueError(f"{d / f} is missing: make the cell's certificates with ronaf certs init {d} --cell NAME")
    cell = (d / "cell.txt").read_text().strip()
    tls = {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
           "listen_certificate": str(d / f"{role}.pem"), "listen_private_key": str(d / f"{role}-key.pem"),
           "connect_certificate": str(d / f"{role}.pem"), "connect_private_key": str(d / f"{role}-key.pem")}
    table: dict = {"transport": {"link": {"tls": tls}}}
    if role == "streamer":
        table["access_control"] = access_policy(cell, ros2)
    return table


def toml_of(table: dict, prefix: str = "zenoh") -> str:
    """A [zenoh] table as TOML (the subset these tables use: strings, booleans, lists of strings,
    nested tables, arrays of tables)."""
    import json

    lines, arrays = [], []
    def nested(v) -> bool:  # a table, or an array of tables
        return isinstance(v, dict) or (isinstance(v, list) and bool(v) and isinstance(v[0], dict))

    scalars = {k: v for k, v in table.items() if not nested(v)}
    if scalars:
        lines.append(f"[{prefix}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in scalars.items()]
        lines.append("")
    for k, v in table.items():
        if isinstance(v, dict):
            lines.append(toml_of(v, f"{prefix}.{k}"))
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            arrays.append((k, v))
    for k, items in arrays:
        for item in items:
            lines.append(f"[[{prefix}.{k}]]")
            lines += [f"{kk} = {json.dumps(vv)}" for kk, vv in item.items()]
            lines.append("")
    return "\n".join(lines)
