"""The [zenoh] table of the config file reaches zenoh: TLS with a verified server certificate, and
access control, between two sessions on loopback (as ``ronaf serve`` and a cell on another host)."""

import datetime
import socket
import threading
import time

import zenoh

from ronaf.compensation.service.config import make_config


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ca_and_server_cert(d, name: str):
    """A self-signed CA and a server certificate for localhost/127.0.0.1 signed by it (PEM files)."""
    import ipaddress

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    now = datetime.datetime.now(datetime.UTC)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"ronaf test CA {name}")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
          .not_valid_after(now + datetime.timedelta(days=1))
          .add_extension(x509.BasicConstraints(ca=True, path_length=None), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "localhost")]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                        x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(ca_key, hashes.SHA256()))
    def pem(c):
        return c.public_bytes(serialization.Encoding.PEM)
    (d / f"{name}-ca.pem").write_bytes(pem(ca))
    (d / f"{name}-cert.pem").write_bytes(pem(cert))
    (d / f"{name}-key.pem").write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                                            serialization.NoEncryption()))
    return d / f"{name}-ca.pem", d / f"{name}-cert.pem", d / f"{name}-key.pem"


def _received(listener_cfg, connector_cfg, keys, wait=3.0):
    """Open both sessions, put one message per key from the connector, return the keys that arrived."""
    got = set()
    lock = threading.Lock()
    a = zenoh.open(listener_cfg)
    try:
        subs = [a.declare_subscriber(k, lambda s: (lock.acquire(), got.add(str(s.key_expr)), lock.release())) for k in keys]
        b = zenoh.open(connector_cfg)
        try:
            t_end = time.monotonic() + wait
            while time.monotonic() < t_end and len(got) < len(keys):
                for k in keys:
                    b.put(k, b"x")
                time.sleep(0.1)
        finally:
            b.close()
        for s in subs:
            s.undeclare()
    finally:
        a.close()
    return got


def test_tls_from_the_config_file_verifies_the_server(tmp_path):
    ca, cert, key = _ca_and_server_cert(tmp_path, "good")
    other_ca, _, _ = _ca_and_server_cert(tmp_path, "other")
    endpoint = f"tls/localhost:{_free_port()}"
    server = tmp_path / "server.toml"
    server.write_text(f'[zenoh.transport.link.tls]\nlisten_private_key = "{key}"\nlisten_certificate = "{cert}"\n'
                      f'root_ca_certificate = "{ca}"\n')
    client = tmp_path / "client.toml"
    client.write_text(f'[zenoh.transport.link.tls]\nroot_ca_certificate = "{ca}"\n')
    stranger = tmp_path / "stranger.toml"
    stranger.write_text(f'[zenoh.transport.link.tls]\nroot_ca_certificate = "{other_ca}"\n')
    k = "ronaf/tls/ft/wrench"
    ok = _received(make_config(listen=[endpoint], config_file=server), make_config(connect=[endpoint], config_file=client), [k])
    assert ok == {k}
    # a client that trusts another CA refuses the server's certificate: nothing gets through
    endpoint2 = f"tls/localhost:{_free_port()}"
    bad = _received(make_config(listen=[endpoint2], config_file=server), make_config(connect=[endpoint2], config_file=stranger),
                    [k], wait=1.5)
    assert bad == set()


def test_access_control_from_the_config_file(tmp_path):
    """The streamer side denies incoming control messages (only sensor data may arrive from this
    peer): the wrench arrives, the control does not."""
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    acl = tmp_path / "acl.toml"
    acl.write_text('''[zenoh.access_control]
enabled = true
default_permission = "allow"

[[zenoh.access_control.rules]]
id = "no-remote-control"
messages = ["put"]
flows = ["ingress"]
permission = "deny"
key_exprs = ["ronaf/*/control"]

[[zenoh.access_control.subjects]]
id = "everyone"

[[zenoh.access_control.policies]]
id = "sensors-only"
rules = ["no-remote-control"]
subjects = ["everyone"]
''')
    keys = ["ronaf/acl/ft/wrench", "ronaf/acl/control"]
    got = _received(make_config(listen=[endpoint], config_file=acl), make_config(connect=[endpoint]), keys, wait=2.0)
    assert got == {"ronaf/acl/ft/wrench"}
    # the same without the table: both arrive (so the denial above is the ACL's doing)
    endpoint2 = f"tcp/127.0.0.1:{_free_port()}"
    assert _received(make_config(listen=[endpoint2]), make_config(connect=[endpoint2]), keys) == set(keys)


def test_exposure_beyond_this_host_needs_mutual_tls_or_authentication():
    from ronaf.compensation.service.config import exposure, is_local

    assert all(is_local(e) for e in ("tcp/127.0.0.1:7447", "tcp/localhost:7447", "tcp/[::1]:7447", "tls/localhost:1",
                                     "unixsock-stream//tmp/ronaf.sock"))
    assert not any(is_local(e) for e in ("tcp/0.0.0.0:7447", "tcp/192.168.1.5:7447", "tcp/robot.lab:7447", "tcp/[::]:7447"))
    mtls = {"transport": {"link": {"tls": {"enable_mtls": True}}}}
    usrpwd = {"transport": {"auth": {"usrpwd": {"user": "ft", "password": "x"}}}}
    assert exposure(["tcp/0.0.0.0:7447"], {}) == ["tcp/0.0.0.0:7447"]
    assert exposure(["tcp/0.0.0.0:7447"], mtls) == ["tcp/0.0.0.0:7447"]  # mutual TLS needs a tls/ endpoint
    assert exposure(["tls/0.0.0.0:7447"], mtls) == []
    assert exposure(["tls/0.0.0.0:7447"], {"transport": {"link": {"tls": {"root_ca_certificate": "ca.pem"}}}}) != []
    assert exposure(["tcp/0.0.0.0:7447"], usrpwd) == []


def test_serve_refuses_to_listen_beyond_this_host_unless_insecure(tmp_path):
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    cli = [sys.executable, "-m", "ronaf.compensation.cli.main", "serve", "--listen", f"tcp/0.0.0.0:{_free_port()}",
           "--duration", "1", "--no-realtime"]
    out = subprocess.run(cli, cwd=root, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "refused" in out.stderr and "ronaf certs init" in out.stderr and "--insecure" in out.stderr
    out = subprocess.run(cli[:-4] + [f"tcp/0.0.0.0:{_free_port()}", "--duration", "1", "--no-realtime", "--insecure"], cwd=root,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "WARNING" in out.stderr and "--insecure" in out.stderr, out.stderr
