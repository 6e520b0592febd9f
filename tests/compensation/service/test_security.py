"""A cell set up with ``ronaf certs``: mutual TLS on loopback with certificates made here, and the
streamer's default-deny access control. The streamer takes each input only from its role."""

import time

import numpy as np
import pytest
import zenoh

from ronaf.compensation.cli.main import main
from ronaf.compensation.online.messages import Command, Control, TrackerPose, Wrench
from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.streamer import Streamer
from ronaf.compensation.service.wire import encode, key
from tests.compensation.service.conftest import free_port, wait_for


@pytest.fixture(scope="module")
def cell_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    assert main(["certs", "init", str(d / "pki"), "--cell", "lab"]) == 0
    for role in ("streamer", "robot", "ft", "tracker", "operator"):
        assert main(["certs", "config", str(d / "pki"), "--role", role, "--out", str(d / f"{role}.toml")]) == 0
    (d / "anonymous.toml").write_text(f'[zenoh.transport.link.tls]\nroot_ca_certificate = "{d / "pki" / "ca.pem"}"\n')
    return d


def sends(ep, cfg, puts):
    """A client with ``cfg`` connects to ``ep`` and puts each (key, payload) a few times."""
    try:
        s = zenoh.open(make_config(connect=[ep], config_file=cfg))
    except Exception:  # noqa: BLE001 - refused at the handshake
        return
    try:
        for _ in range(10):
            for k, data in puts:
                s.put(k, data)
            time.sleep(0.05)
    finally:
        s.close()


def test_each_input_is_taken_only_from_its_role(cell_dir):
    ep = f"tls/localhost:{free_port()}"
    a = zenoh.open(make_config(listen=[ep], config_file=cell_dir / "streamer.toml"))
    st = Streamer(a, cell="lab")
    wrench = (key("lab", "ft", "wrench"), encode(Wrench(1, 1.0, 1, False, np.array([0.0, 0, 5.0, 0, 0, 0]))))
    control = (key("lab", "control"), encode(Control(1, 1.0, Command.STOP)))
    pose = (key("lab", "tracker", "tool", "pose"), encode(TrackerPose(1, 1.0, "tool", 1, True, np.zeros(3), np.array([1.0, 0, 0, 0]))))
    try:
        time.sleep(0.3)
        sends(ep, cell_dir / "anonymous.toml", [wrench, control])  # TLS, but no certificate of the cell
        sends(ep, None, [wrench, control])  # plain TCP to a TLS endpoint
        sends(ep, cell_dir / "operator.toml", [wrench, pose])  # the wrong role for these
        sends(ep, cell_dir / "ft.toml", [control, pose])
        time.sleep(0.5)
        assert st.latest.ft is None and st._command is None and not st.latest.tracker
        sends(ep, cell_dir / "ft.toml", [wrench])
        sends(ep, cell_dir / "tracker.toml", [pose])
        assert wait_for(lambda: st.latest.ft is not None and "tool" in st.latest.tracker, 5.0)
        sends(ep, cell_dir / "operator.toml", [control])
        assert wait_for(lambda: st._command == Command.STOP, 5.0)
    finally:
        st.close()
        a.close()


def test_only_the_operator_may_ask_for_a_run(cell_dir):
    ep = f"tls/localhost:{free_port()}"
    a = zenoh.open(make_config(listen=[ep], config_file=cell_dir / "streamer.toml"))
    st = Streamer(a, cell="lab")
    try:
        time.sleep(0.3)
        for role, answered in (("ft", False), ("operator", True)):
            b = zenoh.open(make_config(connect=[ep], config_file=cell_dir / f"{role}.toml"))
            try:
                time.sleep(0.3)
                replies = list(b.get(key("lab", "run"), payload=b"not a plan", timeout=3.0))
                got = [r for r in replies if (r.ok or r.err) is not None and (r.err is None or b"Timeout" not in
                                                                             r.err.payload.to_bytes())]
                assert bool(got) == answered, (role, replies)
            finally:
                b.close()
        assert st.stats.rejected.get("run_request") == 1  # the operator's (a bad plan); the ft's never came
    finally:
        st.close()
        a.close()
