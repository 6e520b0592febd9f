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
from tests.compensation.service.conftest import BUSY_SIM, busy_config, end_processes, free_port, wait_for, wait_for_line


@pytest.fixture(scope="module")
def cell_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("certs")
    assert main(["certs", "init", str(d / "pki"), "--cell", "lab"]) == 0
    for role in ("streamer", "robot", "ft", "tracker", "operator", "sim"):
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
    pose = (key("lab", "tracker", "tool", "pose"),
            encode(TrackerPose(1, 1.0, "tool", 1, True, np.zeros(3), np.array([1.0, 0, 0, 0]))))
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


@pytest.mark.slow
def test_a_secured_cell_streams_a_plan_to_its_end(cell_dir, plans):
    """ronaf serve, sim and stream as processes, each with its role's table from ronaf certs config:
    mutual TLS and the streamer's default-deny policy on, the plan runs to its end."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[3]
    assert main(["certs", "config", str(cell_dir / "pki"), "--role", "sim", "--out", str(cell_dir / "sim.toml")]) == 0
    ep = f"tls/localhost:{free_port()}"
    cli = [sys.executable, "-m", "ronaf.compensation.cli.main"]
    env = dict(os.environ, PYTHONPATH=str(root))
    logs = [open(cell_dir / f"{n}.log", "w") for n in ("serve", "sim")]  # noqa: SIM115 - closed below
    serve = subprocess.Popen(cli + ["serve", "--cell", "lab", "--config", str(busy_config(cell_dir / "streamer-busy.toml",
                                                                                         cell_dir / "streamer.toml")),
                                    "--listen", ep, "--duration", "60"], cwd=root, env=env, stderr=logs[0])
    sim = subprocess.Popen(cli + ["sim", "--cell", "lab", "--config", str(cell_dir / "sim.toml"), "--connect", ep, "--plan",
                                  str(plans / "short"), "--duration", "60", *BUSY_SIM], cwd=root, env=env, stderr=logs[1])
    try:
        assert wait_for_line(cell_dir / "serve.log", "waiting for", 90), (cell_dir / "serve.log").read_text()
        assert wait_for_line(cell_dir / "sim.log", "ronaf sim:", 90), (cell_dir / "sim.log").read_text()
        time.sleep(1.0)  # the sim's session to the streamer's (TLS handshake)
        out = subprocess.run(cli + ["stream", str(plans / "short"), "--cell", "lab", "--config", str(cell_dir / "operator.toml"),
                                    "--connect", ep, "--timeout", "20"], cwd=root, env=env, capture_output=True, text=True,
                             timeout=90)
        said = [x for x in out.stderr.replace("\r", "\n").splitlines() if x and not x.startswith("streaming ")]
        assert out.returncode == 0 and "outcome: finished" in out.stderr, said
    finally:
        end_processes(serve, sim)
        for f in logs:
            f.close()


def test_the_policy_on_the_ros2_profile(cell_dir):
    """With --ros2 the same roles hold on the ROS 2 topics and services: the operator's start call
    is answered, the F/T driver's is not; the F/T driver's wrench is taken, the operator's is not."""
    from ronaf.compensation.service.profiles import WireProfile
    from ronaf.compensation.service.ros2 import codec as ros2_codec
    from ronaf.compensation.service.ros2.node import call_trigger

    assert main(["certs", "config", str(cell_dir / "pki"), "--role", "streamer", "--ros2",
                 "--out", str(cell_dir / "streamer-ros2.toml")]) == 0
    wire = WireProfile.from_config({"wire": {"profile": "ros2"}}, cell="lab", joint_names=tuple(f"joint{i}" for i in range(1, 7)))
    ep = f"tls/localhost:{free_port()}"
    a = zenoh.open(make_config(listen=[ep], config_file=cell_dir / "streamer-ros2.toml"))
    st = Streamer(a, cell="lab", wire=wire)
    wrench_key = wire.ros2.key("wrench")
    data = ros2_codec.encode_wrench(np.array([0.0, 0, 5.0, 0, 0, 0]), 1.0, "ft_sensor")
    try:
        time.sleep(0.3)
        clients = {r: zenoh.open(make_config(connect=[ep], config_file=cell_dir / f"{r}.toml")) for r in ("ft", "operator")}
        try:
            time.sleep(0.5)
            ok, text = call_trigger(clients["operator"], 0, "/ronaf/start", timeout=3.0)
            assert not ok and "no plan loaded" in text  # answered: the streamer took the call
            ok, text = call_trigger(clients["ft"], 0, "/ronaf/start", timeout=2.0)
            assert not ok and "no server" in text  # the ft role may not call it: never reaches the streamer
            for _ in range(5):
                clients["operator"].put(wrench_key, data)
                time.sleep(0.05)
            time.sleep(0.3)
            assert st.latest.ft is None
            for _ in range(5):
                clients["ft"].put(wrench_key, data)
                time.sleep(0.05)
            assert wait_for(lambda: st.latest.ft is not None, 5.0)
        finally:
            for c in clients.values():
                c.close()
    finally:
        st.close()
        a.close()
