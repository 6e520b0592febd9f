"""The ros2 wire profile against ronaf's own wire, side by side in one run.

    python benchmarks/bench_ros2.py [--n 20000] [--samples 2000]

1. Microseconds per call of the two messages of every cycle: encoding the joint setpoint and
   decoding an F/T wrench (validated), on ronaf's own layout (compensation/service/wire.py) and as
   ROS 2 CDR through rosbags (compensation/service/ros2/codec.py).
2. F/T sample -> setpoint latency over loopback zenoh with the streamer on its F/T clock (the cycle
   runs in the F/T subscriber): until the streamer has published the setpoint, and until the robot's
   side has received it; and the streamer's own share (the sample's decoding, the cycle, the
   setpoint's encoding and put), on each profile.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def per_call(fn, n: int) -> float:
    for _ in range(200):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=20000, help="calls per codec figure")
    ap.add_argument("--samples", type=int, default=2000, help="F/T samples per latency figure")
    args = ap.parse_args()
    from ronaf.compensation.online.messages import Setpoint, State, Wrench
    from ronaf.compensation.service import wire
    from ronaf.compensation.service.ros2 import codec as ros2_codec

    q = np.linspace(-0.5, 0.5, 6)
    joints = tuple(f"joint_{i}" for i in range(1, 7))
    own_sp = Setpoint(1, 1.0, 10, State.RUNNING, q, np.array([0.58, 0.0, 0.25]))
    own_w = wire.encode(Wrench(1, 1.0, 1, False, np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])))
    T = ros2_codec._types()
    msg = T["geometry_msgs/msg/WrenchStamped"](header=T["std_msgs/msg/Header"](stamp=ros2_codec.stamp(1.0), frame_id="ft_sensor"),
                                               wrench=T["geometry_msgs/msg/Wrench"](
                                                   force=T["geometry_msgs/msg/Vector3"](x=1.0, y=2.0, z=3.0),
                                                   torque=T["geometry_msgs/msg/Vector3"](x=0.1, y=0.2, z=0.3)))
    cdr_w = ros2_codec._encode(msg, "wrench")
    rows = [("encode setpoint", per_call(lambda: wire.encode(own_sp), args.n),
             per_call(lambda: ros2_codec.encode_setpoint(q, joints), args.n)),
            ("decode wrench", per_call(lambda: wire.decode(own_w), args.n),
             per_call(lambda: ros2_codec.decode_wrench(cdr_w, "ft_sensor", 1, 2.0), args.n))]
    print(f"{'':18s} {'ronaf wire':>12s} {'ROS 2 CDR':>12s}  (us per call, {args.n} calls)")
    for name, a, b in rows:
        print(f"{name:18s} {a:12.2f} {b:12.2f}")
    latency(args.samples)


def latency(n: int) -> None:
    """F/T sample -> setpoint on both profiles, one after the other in this run."""
    from bench_service import make_plan, sessions

    from ronaf.compensation.service.profiles import WireProfile
    from ronaf.models.robot import Robot

    _, plan = make_plan()
    names = Robot().joint_names
    print(f"\nF/T sample -> setpoint over loopback ({n} samples, streamer on its F/T clock; p50 / p99 us)")
    print(f"{'':10s} {'to published':>18s} {'to received':>18s} {'streamer share':>18s}")
    for name in ("ronaf", "ros2"):
        wire = WireProfile.from_config({"wire": {"profile": name}}, joint_names=names)
        a, b = sessions()
        pub, rec, share = one_profile(plan, wire, a, b, n)
        a.close()
        b.close()
        cols = "".join(f" {np.percentile(x, 50) * 1e6:8.0f} / {np.percentile(x, 99) * 1e6:6.0f}" for x in (pub, rec, share))
        print(f"{name:10s}{cols}")


def one_profile(plan, wire, a, b, n: int):
    """(to published, to received, streamer share) in s for ``n`` F/T samples on ``wire``."""
    import threading

    from ronaf.compensation.online.messages import Command, RobotState, Wrench
    from ronaf.compensation.online.safety import SafetyLimits
    from ronaf.compensation.online.settings import CorrectorConfig
    from ronaf.compensation.service import wire as own
    from ronaf.compensation.service.ros2 import codec as ros2_codec
    from ronaf.compensation.service.ros2.names import encode_attachment
    from ronaf.compensation.service.streamer import Streamer

    st = Streamer(a, config=CorrectorConfig(limits=SafetyLimits(dt=plan.dt)), clock="ft", wire=wire)
    st.load(plan)
    published, entered = [], []

    class Timed:  # the setpoint publisher, stamping when each put has returned
        def __init__(self, p):
            self.p = p

        def put(self, data):
            self.p.put(data)
            published.append(time.perf_counter())

    st._pubs["setpoint"] = Timed(st._pubs["setpoint"])
    on_input = st._on_input

    def timed_input(sample):
        entered.append(time.perf_counter())
        on_input(sample)

    for sub in st._subs:  # the inputs through the timed entry point (same decoding and cycle)
        sub.undeclare()
    st._subs = [st.port.subscribe(k, role, body, timed_input) for k, role, body in st.port.inputs]
    keys = {role: k for k, role, _ in st.port.inputs}
    robot_key = keys.get("state") or keys["joint_state"]
    setpoint_key = st.port.keys["setpoint"]
    got = threading.Event()
    sub = b.declare_subscriber(setpoint_key, lambda s: got.set())
    att = (lambda k: encode_attachment(k, time.time_ns(), bytes(16))) if wire.name == "ros2" else (lambda k: None)

    def robot(k, t):
        if wire.name == "ros2":
            return ros2_codec.encode_joint_state(plan.q[0], wire.joint_names, t)
        return own.encode(RobotState(k, t, plan.q[0]))

    def wrench(k, t, w):
        if wire.name == "ros2":
            return ros2_codec.encode_wrench(w, t, wire.ros2.sensor_frame)
        return own.encode(Wrench(k, t, k, False, w))

    pub_ft = b.declare_publisher(keys["wrench"], express=True)
    pub_robot = b.declare_publisher(robot_key, express=True)
    pub_robot.put(robot(1, 1.0), attachment=att(1))
    time.sleep(0.3)
    for k in range(2, 100):  # the tare, then start
        pub_ft.put(wrench(k, 1.0 + k * plan.dt, np.zeros(6)), attachment=att(k))
        time.sleep(plan.dt)
    st.command(Command.START)
    lat_pub, lat, share = [], [], []
    for k in range(100, 100 + n):
        got.clear()
        published.clear()
        entered.clear()
        t = 1.0 + k * plan.dt
        pub_robot.put(robot(k, t), attachment=att(k))
        time.sleep(0.0005)
        entered.clear()
        t0 = time.perf_counter()
        pub_ft.put(wrench(k, t, np.array([0.5, 0, 2.0, 0, 0, 0])), attachment=att(k))
        if got.wait(1.0):
            lat.append(time.perf_counter() - t0)
            if published and entered:
                lat_pub.append(published[0] - t0)
                share.append(published[0] - entered[0])
    sub.undeclare()
    st.close()
    return np.array(lat_pub), np.array(lat), np.array(share)


if __name__ == "__main__":
    main()
