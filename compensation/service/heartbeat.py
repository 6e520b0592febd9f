"""The operator's heartbeat: what ``ronaf stream`` sends while it follows a run, as an enabling
switch is held. A run started or resumed from another process goes on only while heartbeats come
(``[safety] operator_timeout_ms``, docs/PROTOCOL.md); when they stop, the streamer feed-holds and
pauses."""

from __future__ import annotations

import threading
import time

from ronaf.compensation.service.audit import client_attachment
from ronaf.compensation.service.wire import Command, Control, encode, key

PERIOD_S = 0.1  # s between heartbeats: five to a default operator timeout of 0.5 s


class Heartbeat:
    """A HEARTBEAT control on ``ronaf/<cell>/control`` every ``period`` s of wall time, on its own
    thread, from construction until :meth:`stop` (or the session's end). Usable as a context
    manager."""

    def __init__(self, session, cell: str = "ronaf", period: float = PERIOD_S, who: str = "ronaf stream") -> None:
        self.s, self.cell, self.period = session, cell, period
        self.attachment = client_attachment(session, who)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ronaf-heartbeat", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        seq = 0
        k = key(self.cell, "control")
        while not self._stop.is_set():
            seq += 1
            try:
                self.s.put(k, encode(Control(seq, time.monotonic(), Command.HEARTBEAT)), attachment=self.attachment)
            except Exception:  # noqa: BLE001 - the session is closing: the heartbeat ends with it
                return
            self._stop.wait(self.period)

    def stop(self) -> None:
        """Stop beating (the streamer pauses its run within its operator timeout)."""
        self._stop.set()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> Heartbeat:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
