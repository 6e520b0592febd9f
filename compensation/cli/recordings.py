"""``ronaf replay`` and ``ronaf record``: what a run's recording holds, and a recording left by a
recorder that was killed, repaired."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from ronaf.compensation.cli.common import add_common, session


def add_record(p: argparse.ArgumentParser) -> None:
    p.description = ("ronaf record repair FILE.mcap: a recorder killed without closing (SIGKILL, a power cut) leaves "
                     ".FILE.mcap.<pid>.tmp beside FILE.mcap, flushed at least every 0.5 s; repair rebuilds a complete MCAP "
                     "under FILE.mcap from every whole chunk of it (everything up to its last half second), reads it "
                     "back, and removes the left-over file.")
    p.add_argument("action", choices=("repair",), help="what to do with the recording")
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="the recording's name (as given to ronaf serve --record), "
                                                                 "or the left-over .tmp file itself")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.mcap", help="write the repaired recording here instead")


def run_record(args) -> int:
    from ronaf.compensation.service.recording import repair_recording

    r = repair_recording(args.file, args.out)
    print(f"repaired {r.source.name} into {r.path}: {r.messages} messages over {r.span_s:.2f} s", file=sys.stderr)
    return 0


def add_replay(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", type=Path, metavar="FILE.mcap", help="a recording from ronaf serve --record")
    add_common(p)
    p.add_argument("--publish", action="store_true", help="re-publish the messages on zenoh at the recorded pace")
    p.add_argument("--speed", type=float, default=1.0, help="replay speed factor with --publish (default 1)")


def run_replay(args) -> int:
    from ronaf.compensation.service.recording import ENCODING, read_recording, recording_in_progress, summarize

    path, in_progress = args.file, False
    if not path.is_file() and (tmp := recording_in_progress(path)) is not None:
        print(f"{path} is still being recorded (the run is still going): reading what {tmp.name} holds so far, "
              "up to its last complete chunk", file=sys.stderr)
        path, in_progress = tmp, True
    summ = summarize(path, in_progress)
    print(f"recording {args.file}: {sum(summ['counts'].values())} messages over {summ['span_s']:.2f} s, "
          f"{summ['invalid']} invalid")
    for k, n in sorted(summ["counts"].items()):
        print(f"  {n:8d}  {k}")
    for t, state, text in summ["status"]:
        print(f"  status {state.lower():10s} {text}")
    for a in summ["audit"]:
        who = a.get("requester", {})
        print(f"  audit  {a.get('what', '?'):8s} {a.get('detail', ''):20s} {'accepted' if a.get('accepted') else 'refused'} "
              f"from {who.get('user', '?')}@{who.get('host', '?')} ({who.get('zid') or who.get('ros2_gid') or 'unknown'})"
              + (f": {a['reason']}" if a.get("reason") else ""))
    if args.publish:
        import os

        from ronaf.compensation.service.ros2.names import encode_attachment

        s = session(args)
        t_first = None
        t_start = time.monotonic()
        gid, seq = os.urandom(16), 0
        for r in read_recording(path, in_progress):
            if isinstance(r.msg, Exception):
                continue
            t_first = r.log_time_s if t_first is None else t_first
            wait = (r.log_time_s - t_first) / args.speed - (time.monotonic() - t_start)
            if wait > 0:
                time.sleep(wait)
            seq += 1  # CDR samples carry rmw_zenoh's attachment, as their subscribers expect
            s.put(r.key, r.data, attachment=None if r.encoding == ENCODING else encode_attachment(seq, time.time_ns(), gid))
        s.close()
    return 0
