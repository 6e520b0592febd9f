"""Who asked the streamer for what: every control command, run and plan request and ROS 2 service
call is logged and recorded (the ``ronaf/<cell>/audit`` channel of the recording, JSON) with the
requester and whether it was taken.

The requester is what the request says of itself: ronaf's clients attach their zenoh id, user and
host (``client_attachment``), rmw_zenoh's clients their gid. zenoh does not hand the peer's
authenticated identity to the application; with the access control of ``ronaf certs`` on, only the
operator's certificate can reach these at all, which the record states as ``"authenticated"``.
"""

from __future__ import annotations

import getpass
import json
import logging
import socket
import time

log = logging.getLogger("ronaf.audit")

AUDIT_SCHEMA = json.dumps({"type": "object", "properties": {
    "t": {"type": "number", "description": "wall-clock time of the request, s since the epoch"},
    "what": {"type": "string"}, "detail": {"type": "string"}, "accepted": {"type": "boolean"},
    "reason": {"type": "string"}, "requester": {"type": "object"}, "authenticated": {"type": "string"}}}).encode()


def client_attachment(session, command: str) -> bytes:
    """What a ronaf client says of itself with a request (JSON: zenoh id, user, host, command)."""
    try:
        user = getpass.getuser()
    except (KeyError, OSError):
        user = "?"
    return json.dumps({"zid": str(session.info.zid()), "user": user, "host": socket.gethostname(),
                       "command": command}).encode()


def requester_of(attachment) -> dict:
    """The requester an attachment names: a ronaf client's JSON, rmw_zenoh's gid, or unknown."""
    if attachment is None:
        return {"unknown": "no attachment"}
    data = attachment.to_bytes() if hasattr(attachment, "to_bytes") else bytes(attachment)
    try:
        d = json.loads(data.decode("utf-8"))
        if isinstance(d, dict):
            return {k: str(v)[:100] for k, v in d.items() if k in ("zid", "user", "host", "command")}
    except (UnicodeDecodeError, json.JSONDecodeError):
        pass
    try:
        from ronaf.compensation.service.ros2.names import decode_attachment

        seq, _, gid = decode_attachment(data)
        return {"ros2_gid": gid.hex(), "sequence_number": seq}
    except Exception:  # noqa: BLE001 - neither: say so
        return {"unknown": f"{len(data)}-byte attachment"}


class Audit:
    """Logs and records each request (``recorder``: the run's Recorder or None; ``authenticated``:
    what the access control vouches for, e.g. "operator certificate", or "" when it is off)."""

    def __init__(self, cell: str, recorder=None, authenticated: str = "") -> None:
        self.key, self.recorder, self.authenticated = f"ronaf/{cell}/audit", recorder, authenticated
        self.entries = 0

    def __call__(self, what: str, detail: str, accepted: bool, reason: str, requester: dict) -> dict:
        entry = {"t": time.time(), "what": what, "detail": detail, "accepted": bool(accepted), "reason": reason,
                 "requester": requester, "authenticated": self.authenticated}
        (log.info if accepted else log.warning)("%s %s from %s: %s%s", what, detail, requester,
                                                 "accepted" if accepted else "refused", f" ({reason})" if reason else "")
        if self.recorder is not None:
            self.recorder.write_json(self.key, entry, "ronaf.audit", AUDIT_SCHEMA)
        self.entries += 1
        return entry
