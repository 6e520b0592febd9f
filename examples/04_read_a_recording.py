"""Read a recording: the MCAP file ``ronaf serve --record`` wrote (03's run.mcap), opened with the
mcap library as any MCAP tool would, each message decoded with ronaf's wire (docs/PROTOCOL.md).

    python examples/04_read_a_recording.py [RUN.mcap]   # default ./example-stream/run.mcap

Prints the channels and their message counts, what the streamer said, how far the robot's measured
joints stayed behind the setpoints, and the F/T force met; draws the force and the joints into
recording.png beside the file. (``ronaf replay RUN.mcap`` prints the same in full; Foxglove opens it.)"""

import io
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib
import numpy as np
from mcap.reader import make_reader

from ronaf.compensation.service.wire import decode
from ronaf.models.io import atomic_write_bytes

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after the backend is chosen


def main(path: Path) -> None:
    by_topic = defaultdict(list)  # topic -> [(log time s, message)]
    with open(path, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages(log_time_order=True):
            if channel.message_encoding == "ronaf-v1":  # the audit trail is JSON
                by_topic[channel.topic].append((message.log_time * 1e-9, decode(message.data)))
    for topic, msgs in sorted(by_topic.items()):
        print(f"{topic:36s} {len(msgs):6d} messages")
    for t, s in by_topic["ronaf/ronaf/status"]:
        print(f"status   {s.state.name.lower():10s} at setpoint {s.index:5d}: {s.text}")

    setpoints = by_topic["ronaf/ronaf/robot/setpoint"]
    states = by_topic["ronaf/ronaf/robot/state"]
    t_sp = np.array([t for t, _ in setpoints])
    q_sp = np.array([m.q for _, m in setpoints])
    t_q = np.array([t for t, _ in states])
    q_meas = np.array([m.q for _, m in states])
    # the measured joints against the setpoint sent last before each measurement
    last = np.searchsorted(t_sp, t_q, side="right") - 1
    ok = last >= 0
    lag = np.abs(q_meas[ok] - q_sp[last[ok]]).max(axis=1)
    print(f"robot    {len(states)} states: measured joints within {np.degrees(lag).max():.4f} deg of the last setpoint")
    wrenches = by_topic["ronaf/ronaf/ft/wrench"]
    t_f = np.array([t for t, _ in wrenches])
    force = np.array([np.linalg.norm(m.wrench[:3]) for _, m in wrenches])
    print(f"F/T      {len(wrenches)} samples over {t_f[-1] - t_f[0]:.1f} s, |F| up to {force.max():.1f} N "
          f"(median while above 1 N: {np.median(force[force > 1.0]) if (force > 1.0).any() else 0.0:.1f} N)")

    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    a.plot(t_f - t_sp[0], force, lw=0.6)
    a.set(ylabel="|F| (N, sensor)")
    b.plot(t_sp - t_sp[0], np.degrees(q_sp - q_sp[0]), lw=0.8)
    b.set(xlabel="t since the first setpoint (s)", ylabel="setpoint - first (deg)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    atomic_write_bytes(path.with_name("recording.png"), buf.getvalue())
    print(f"wrote    {path.with_name('recording.png')}")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("example-stream") / "run.mcap")
