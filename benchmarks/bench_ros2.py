"""The ros2 wire profile's CDR codec against ronaf's own wire, per message, side by side.

    python benchmarks/bench_ros2.py [--n 20000]

Prints microseconds per call of the two messages of every cycle: encoding the joint setpoint and
decoding an F/T wrench (validated), on ronaf's own layout (compensation/service/wire.py) and as ROS 2
CDR through rosbags (compensation/service/ros2_codec.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def per_call(fn, n: int) -> float:
    for _ in range(200):
        fn()
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=20000)
    args = ap.parse_args()
    from ronaf.compensation.online.messages import Setpoint, State, Wrench
    from ronaf.compensation.service import ros2_codec, wire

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
    rows = [("encode setpoint", per_call(lambda: wire.encode(own_sp), args.n), per_call(lambda: ros2_codec.encode_setpoint(q, joints), args.n)),
            ("decode wrench", per_call(lambda: wire.decode(own_w), args.n),
             per_call(lambda: ros2_codec.decode_wrench(cdr_w, "ft_sensor", 1, 2.0), args.n))]
    print(f"{'':18s} {'ronaf wire':>12s} {'ROS 2 CDR':>12s}  (us per call, {args.n} calls)")
    for name, a, b in rows:
        print(f"{name:18s} {a:12.2f} {b:12.2f}")


if __name__ == "__main__":
    main()
