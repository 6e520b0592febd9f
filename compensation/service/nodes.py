"""The zenoh nodes: the streamer (next to the robot controller) and the simulated cell.

Both are thin: they decode and validate messages, hand them to the pure core (Corrector, SimCell)
and publish what comes out. ``tick`` runs one cycle; ``run`` repeats it at wall-clock pace with
deadline monitoring. Bad messages are rejected, counted, and never stop the node.
"""

from __future__ import annotations

import gc
import io
import json
import logging
import tempfile
import threading
import time
import tomllib
import weakref
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from ronaf.compensation.online.corrector import Corrector, CorrectorConfig
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.precomp.job import PlanJob, make_plan_dir
from ronaf.compensation.service.realtime import RealtimeSettings, collect_between_runs, enter_realtime, leave_realtime
from ronaf.compensation.service.recording import Recorder
from ronaf.compensation.service.sim_bridge import Latest, Sequencer, cell_messages
from ronaf.compensation.service.wire import (BODIES, Command, Control, RobotState, Setpoint, State, Status, TrackerPose, WireError,
                               Wrench, decode, encode, key)
from ronaf.models.cell import SimCell
from ronaf.models.errors import RonafValueError
from ronaf.models.jit import warm_up as warm_up_kernels
from ronaf.models.robot import Robot

PLAN_FILES = ("plan.csv", "joints.csv", "plan.json")
log = logging.getLogger("ronaf.service")


# ----------------------------------------------------------------------------- sessions
def make_config(mode: str = "peer", listen: list[str] | tuple = (), connect: list[str] | tuple = (),
                config_file: str | Path | None = None, scouting: bool = False) -> zenoh.Config:
    """A zenoh config: explicit endpoints, multicast scouting off unless asked; a TOML file's
    ``[zenoh]`` table holds further zenoh settings as dotted JSON5 paths (TLS, authentication,
    access control), e.g. ``"transport/link/tls/root_ca_certificate" = "ca.pem"``."""
    if mode not in ("peer", "router", "client"):
        raise RonafValueError(f"zenoh mode must be peer, router or client, got {mode!r}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(bool(scouting)))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if config_file:
        table = read_config(config_file).get("zenoh", {})
        for path, value in _flatten(table):
            cfg.insert_json5(path, json.dumps(value))
    return cfg


def read_config(path: str | Path) -> dict:
    path = Path(path)
    try:
        return tomllib.loads(path.read_text())
    except FileNotFoundError as e:
        raise RonafValueError(f"config file not found: {path}") from e
    except tomllib.TOMLDecodeError as e:
        raise RonafValueError(f"{path.name}: not valid TOML: {e}") from e


def _flatten(d: dict, prefix: str = ""):
    for k, v in d.items():
        p = f"{prefix}/{k}" if prefix else k
        if isinstance(v, dict) and not any("/" in kk for kk in v):
            yield from _flatten(v, p)
        else:
            yield p, v


# ----------------------------------------------------------------------------- plan transfer
def pack_plan(plan_dir: str | Path) -> bytes:
    """The plan directory's files as one zip (for the run queryable and the plan reply)."""
    plan_dir = Path(plan_dir)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name in PLAN_FILES:
            f = plan_dir / name
            if not f.is_file():
                raise RonafValueError(f"{plan_dir} is not a plan directory: {name} is missing")
            z.write(f, name)
    return buf.getvalue()


def unpack_plan(data: bytes, dest: str | Path) -> Path:
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            names = set(z.namelist())
            if not set(PLAN_FILES) <= names:
                raise RonafValueError(f"plan payload lacks {sorted(set(PLAN_FILES) - names)}")
            for name in PLAN_FILES:
                (dest / name).write_bytes(z.read(name))
    except zipfile.BadZipFile as e:
        raise RonafValueError("plan payload is not a zip of a plan directory") from e
    return dest


# ----------------------------------------------------------------------------- the streamer
# the message type each input key ends with
_EXPECTED = {"wrench": Wrench, "state": RobotState, "control": Control, "pose": TrackerPose}


@dataclass
class Stats:
    ticks: int = 0
    sent: int = 0
    refused: int = 0
    deadline_misses: int = 0
    lateness: list = field(default_factory=list)
    # the same while a plan runs (the streamer: RUNNING, HOLD, FEED_HOLD, RETRACT), where a late tick matters
    run_deadline_misses: int = 0
    run_lateness: list = field(default_factory=list)
    rejected: dict = field(default_factory=dict)


CLOCKS = ("timer", "ft")
ACTIVE = (State.RUNNING, State.HOLD, State.FEED_HOLD, State.RETRACT)  # a run in progress
# --clock ft: how early (in periods) a sample may be and still start the next period. Small, so that
# a sensor sampling at a multiple of the cycle (1 kHz against 4 ms) has no sample near the boundary,
# where rounding would decide which sample starts the period
FT_CLOCK_EARLY = 0.1


class Streamer:
    """Subscribes tracker, F/T, robot state and control; publishes a setpoint every dt and every
    state change on status; serves the ``plan`` (compute a plan) and ``run`` (load one) queryables.

    ``clock``: "timer" ticks every dt on the streamer's own clock (``run``); "ft" runs each cycle in the
    F/T subscriber, on the first sample of each period (by the samples' source time; the sensor may
    sample faster than the controller's cycle), so the setpoint carries that force without waiting
    for the next tick. With "ft", ``run`` still ticks as a watchdog whenever no sample came for
    1.5 dt, so a silent F/T sensor is held and fed-held as with the timer."""

    def __init__(self, session: zenoh.Session, cell: str = "ronaf", robot: Robot | None = None,
                 config: CorrectorConfig = CorrectorConfig(), recorder: Recorder | None = None,
                 work_dir: str | Path | None = None, clock: str = "timer", polled: bool = False) -> None:
        if clock not in CLOCKS:
            raise RonafValueError(f"clock must be one of {CLOCKS}, got {clock!r}")
        self.clock = clock
        # polled: inputs queue in zenoh FIFO channels and ``poll`` handles them on the caller's thread
        # (for a driver that steps the streamer itself, the dry run's lockstep: no second Python
        # thread, no GIL hand-over); otherwise zenoh's threads call ``_on_input`` as samples arrive
        self._tick_lock = threading.Lock()  # the F/T callback and the watchdog may both tick
        self._last_ft_tick = -np.inf  # time.monotonic() of the last cycle run on an F/T sample
        self._next_ft_cycle_t = -np.inf  # source time (s) of the next period on the F/T clock
        self.session, self.cell = session, cell
        self.realtime: dict[str, str] = {}  # what enter_realtime did, when run with real-time settings
        self.robot = robot or Robot()
        self.config = config
        self.recorder = recorder
        self.work_dir = Path(work_dir or tempfile.mkdtemp(prefix="ronaf-serve-"))
        self.latest = Latest()
        self.lock = threading.Lock()
        self.stats = Stats()
        self.corrector: Corrector | None = None
        self.plan: StreamPlan | None = None
        self._command: Command | None = None
        self._robot_arrival: float | None = None
        self._seq = Sequencer()
        inputs = [key(cell, "ft", "wrench"), key(cell, "robot", "state"), key(cell, "control")] + \
            [key(cell, "tracker", b, "pose") for b in BODIES]
        self._subs = [session.declare_subscriber(k, _polled_handler() if polled else _weak(self._on_input)) for k in inputs]
        # setpoints are never dropped by zenoh (BLOCK): a lost setpoint is a gap at the controller;
        # a blocked put shows up as a late tick, which the deadline monitor counts
        self._pub_set = session.declare_publisher(key(cell, "robot", "setpoint"), congestion_control=zenoh.CongestionControl.BLOCK,
                                                  priority=zenoh.Priority.REAL_TIME, express=True)
        self._pub_status = session.declare_publisher(key(cell, "status"))
        self._queryables = [session.declare_queryable(key(cell, "plan"), _weak(self._on_plan_query)),
                            session.declare_queryable(key(cell, "run"), _weak(self._on_run_query))]

    # --- inputs
    def _on_input(self, sample: zenoh.Sample) -> None:
        k = str(sample.key_expr)
        data = sample.payload.to_bytes()
        if self.recorder is not None:
            self.recorder.write(k, data)
        try:
            msg = decode(data)
            expected = _EXPECTED[k.rsplit("/", 1)[-1]]
            if not isinstance(msg, expected):
                raise WireError("type", f"{type(msg).__name__} on {k}")
            if isinstance(msg, TrackerPose) and f"/tracker/{msg.body}/" not in k:
                raise WireError("range", f"tracker body {msg.body} on {k}")
        except WireError as e:
            with self.lock:
                self.stats.rejected[e.kind] = self.stats.rejected.get(e.kind, 0) + 1
            return
        with self.lock:
            if isinstance(msg, Control):
                self._command = msg.command
            else:
                self.latest.take(msg)
                if isinstance(msg, RobotState):
                    self._robot_arrival = time.monotonic()
        dt = self.config.limits.dt
        if self.clock == "ft" and isinstance(msg, Wrench) and msg.t_source >= self._next_ft_cycle_t - FT_CLOCK_EARLY * dt:
            # the first sample of a new period: periods every dt on the samples' clock, re-anchored
            # after a gap; a sample up to FT_CLOCK_EARLY dt early (time-stamp jitter) counts
            nxt = self._next_ft_cycle_t + dt
            self._next_ft_cycle_t = nxt if msg.t_source < nxt else msg.t_source + dt
            try:
                self._last_ft_tick = time.monotonic()
                self.tick(now=msg.t_source)
            except Exception as e:  # noqa: BLE001 - the subscriber must survive (publishing failed): logged, counted
                log.error("F/T-clocked cycle failed outside the corrector", exc_info=e)
                with self.lock:
                    _count_tick_error(self.stats, e)

    def poll(self) -> int:
        """Handle every queued input (``polled`` streamers); returns how many there were."""
        n = 0
        for sub in self._subs:
            while (sample := sub.try_recv()) is not None:
                self._on_input(sample)
                n += 1
        return n

    # --- queryables
    def _on_plan_query(self, query: zenoh.Query) -> None:
        try:
            req = json.loads(query.payload.to_bytes().decode("utf-8")) if query.payload else {}
            out = plan_from_request(req, self.work_dir / f"plan-{int(time.time() * 1e3)}")
            query.reply(query.key_expr, pack_plan(out))
        except Exception as e:  # a bad request must never take the streamer down
            query.reply_err(json.dumps({"ok": False, "error": str(e)}).encode())

    def _on_run_query(self, query: zenoh.Query) -> None:
        try:
            if self.corrector is not None and self.corrector.state.mode in ACTIVE:
                raise RonafValueError("a plan is running: stop it first")
            d = unpack_plan(query.payload.to_bytes() if query.payload else b"", self.work_dir / f"run-{int(time.time() * 1e3)}")
            self.load(StreamPlan.from_dir(d))
            query.reply(query.key_expr, json.dumps({"ok": True, "rows": self.plan.n, "duration_s": self.plan.duration}).encode())
        except Exception as e:
            query.reply_err(json.dumps({"ok": False, "error": str(e)}).encode())

    def load(self, plan: StreamPlan) -> None:
        corrector = Corrector(plan, self.robot, self.config)  # built outside the lock: ticks go on meanwhile
        corrector.warm_up()  # no cycle of the run waits for a kernel to compile
        with self.lock:
            self.plan, self.corrector = plan, corrector
        # the plan and the corrector live for the whole run: move them out of the cyclic collector's
        # reach, so its full scans during the run stay short
        gc.collect()
        gc.freeze()

    # --- one cycle
    def sensor_now(self) -> float | None:
        """The sensors' clock now: the newest robot state's source time plus the local time since
        it arrived (sample ages are judged on the sensors' clock, not by arrival)."""
        r = self.latest.robot
        if r is None or self._robot_arrival is None:
            return None
        return r.t_source + (time.monotonic() - self._robot_arrival)

    def tick(self, now: float | None = None) -> Setpoint | None:
        """One cycle; ``now`` on the sensors' clock (default: estimated from the robot state)."""
        with self._tick_lock:
            return self._tick(now)

    def _watchdog_tick(self) -> Setpoint | None:
        """The periodic tick of ``run``: every dt with the timer clock; with the F/T clock only
        while the samples have stopped (none for 1.5 dt; then every dt)."""
        if self.clock == "ft" and time.monotonic() - self._last_ft_tick < 1.5 * self.config.limits.dt:
            return None
        return self.tick()

    def _tick(self, now: float | None) -> Setpoint | None:
        with self.lock:
            corr = self.corrector
            cmd, self._command = self._command, None
            ft, robot, tracker = self.latest.ft, self.latest.robot, dict(self.latest.tracker)
            t = now if now is not None else self.sensor_now()
        if corr is None or t is None:
            return None
        try:
            out = corr.step(t, ft, tracker, robot, cmd)
        except Exception as e:  # noqa: BLE001 - any error in a cycle ends in a safe state, never a running stream
            log.error("cycle at t = %.3f s failed; the stream goes to a safe state", t, exc_info=e)
            _count_tick_error(self.stats, e)
            out = corr.fault(t, e)
        self.stats.ticks += 1
        for state, reason, text in out.events:
            msg = Status(self._seq.next("status"), t, state, int(reason), out.index, text)
            data = encode(msg)
            self._pub_status.put(data)
            if self.recorder is not None:
                self.recorder.write(key(self.cell, "status"), data, t)
        if not out.sent:
            self.stats.refused += 1
            return None
        sp = Setpoint(self._seq.next("setpoint"), t, out.index, out.state, out.q, out.p_cmd_W)
        data = encode(sp)
        self._pub_set.put(data)
        if self.recorder is not None:
            self.recorder.write(key(self.cell, "robot", "setpoint"), data, t)
        self.stats.sent += 1
        return sp

    def run(self, stop: threading.Event, dt: float | None = None, realtime: RealtimeSettings | None = None) -> Stats:
        """Tick at wall-clock pace until ``stop`` is set; counts deadline misses (a tick starting
        more than half a period late). ``realtime``: what the OS offers a real-time loop, applied
        to this thread (compensation/realtime.py); the verdicts go to ``self.realtime``. With the
        garbage collector off, it collects once each time a run has ended (stopped or finished),
        outside any cycle of a run."""
        def active() -> bool:
            c = self.corrector
            return c is not None and c.state.mode in ACTIVE

        if realtime is None:
            return _run_periodic(self._watchdog_tick, stop, dt or self.config.limits.dt, self.stats, active=active)
        self.realtime = enter_realtime(realtime)
        ran = [False]

        def between_runs() -> bool:
            c = self.corrector
            if c is None or not realtime.gc_off:
                return False
            if c.state.mode in ACTIVE:
                ran[0] = True
            elif ran[0]:
                ran[0] = False
                collect_between_runs()
                return True
            return False

        try:
            return _run_periodic(self._watchdog_tick, stop, dt or self.config.limits.dt, self.stats, between_runs, active)
        finally:
            leave_realtime(realtime)

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        for q in self._queryables:
            q.undeclare()
        gc.unfreeze()  # what load() froze may be collected again


def _run_periodic(fn, stop: threading.Event, dt: float, stats: Stats, housekeeping=None, active=None) -> Stats:
    """Call ``fn`` every dt until ``stop``; ``housekeeping()`` after each call may do work that is
    no cycle's (it returns True when it did): the next deadline is then taken afresh, not counted late.
    ``active()``: whether a run is in progress (its ticks are also counted in ``run_*``)."""
    t0 = time.perf_counter()
    k = 0
    while not stop.is_set():
        k += 1
        deadline = t0 + k * dt
        while True:
            rest = deadline - time.perf_counter()
            if rest <= 0:
                break
            time.sleep(rest - 0.001 if rest > 0.0015 else 0.0)  # coarse sleep, then yield until the deadline
        late = time.perf_counter() - deadline
        stats.lateness.append(late)
        running = active is not None and active()
        if running:
            stats.run_lateness.append(late)
        if late > dt / 2:
            stats.deadline_misses += 1
            stats.run_deadline_misses += running
            if late > 5 * dt:  # far behind (e.g. the machine stalled): skip ahead rather than burst
                k += int(late / dt)
        try:
            fn()
        except Exception as e:  # noqa: BLE001 - the loop must survive (the corrector's own errors are handled in the tick)
            log.error("periodic tick failed", exc_info=e)
            _count_tick_error(stats, e)
        if housekeeping is not None and housekeeping():
            t0, k = time.perf_counter(), 0
    return stats


def _count_tick_error(stats: Stats, e: Exception) -> None:
    k = "tick_error:" + type(e).__name__
    stats.rejected[k] = stats.rejected.get(k, 0) + 1


def plan_from_request(req: dict, out_dir: Path) -> Path:
    """Plan for a request {"shape": path|"dummy", "units": "mm", "placement": [[4x4]], "params":
    {option: value, ...}} (the options of ``ronaf plan``, in its units) into ``out_dir``."""
    if not isinstance(req, dict):
        raise RonafValueError("plan request must be a JSON object")
    unknown = set(req) - {"shape", "units", "placement", "params"}
    if unknown:
        raise RonafValueError(f"plan request: unknown fields {sorted(unknown)} (known: shape, units, placement, params)")
    params = dict(req.get("params") or {})
    if not isinstance(req.get("params") or {}, dict) or {"out", "shape", "placement", "stiffness"} & {k.replace("-", "_") for k in params}:
        raise RonafValueError("plan request: params must be an object of plan options (not out, shape, placement or stiffness)")
    job = PlanJob.from_options({"shape": req.get("shape", "dummy"), "units": req.get("units")} | params, "plan request")
    if req.get("placement") is not None:
        f = Path(out_dir).with_suffix(".placement.json")
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps({"X_WI": req["placement"]}))
        job = job.with_(placement=f)
    return make_plan_dir(job, out_dir, picture=False)


# ----------------------------------------------------------------------------- the simulated cell
class SimNode:
    """The simulated cell on zenoh: executes the newest setpoint each period and publishes what its
    sensors produced. ``ft_enabled(t)`` can silence the F/T (to test staleness). ``ft_latest_only``
    publishes only the newest of the period's F/T samples (the sensor samples at 1 kHz, four per
    4 ms period): the streamer takes the newest sample each cycle and nothing else, so its inputs are
    the same, with three messages fewer per period (the dry run's lockstep uses it)."""

    def __init__(self, session: zenoh.Session, sim: SimCell, cell: str = "ronaf", recorder: Recorder | None = None,
                 ft_enabled=None, ft_latest_only: bool = False, polled: bool = False) -> None:
        warm_up_kernels()  # the cell's stock and feed-direction kernels, before the first period
        self.ft_latest_only = ft_latest_only
        if ft_latest_only:
            sim.ft_newest_only = True  # the samples that would not be published are not produced either
        self.session, self.sim, self.cell = session, sim, cell
        self.recorder = recorder
        self.ft_enabled = ft_enabled or (lambda t: True)
        self.realtime: dict[str, str] = {}
        self.q_set: np.ndarray | None = None
        self.setpoints = 0
        self.rejected = 0
        self.lock = threading.Lock()
        self._seq = Sequencer()
        self._pubs: dict[str, zenoh.Publisher] = {}
        # polled as in Streamer: setpoints queue until ``poll``
        self._sub = session.declare_subscriber(key(cell, "robot", "setpoint"), _polled_handler() if polled else _weak(self._on_setpoint))
        self.stats = Stats()

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode(sample.payload.to_bytes())
            if not isinstance(msg, Setpoint):
                raise WireError("type", "not a setpoint")
        except WireError:
            self.rejected += 1
            return
        with self.lock:
            self.q_set = msg.q
            self.setpoints += 1

    def _pub(self, suffix: str) -> zenoh.Publisher:
        p = self._pubs.get(suffix)
        if p is None:
            p = self._pubs[suffix] = self.session.declare_publisher(
                f"ronaf/{self.cell}/{suffix}", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        return p

    def tick(self):
        with self.lock:
            q = self.q_set
        step = self.sim.step(q if q is not None else self.sim.servo.q)
        msgs = cell_messages(step, self._seq)
        last_ft = -1
        for i, (suffix, _) in enumerate(msgs):
            if suffix == "ft/wrench":
                last_ft = i
        for i, (suffix, msg) in enumerate(msgs):
            if suffix == "ft/wrench" and (not self.ft_enabled(step.t) or (self.ft_latest_only and i != last_ft)):
                continue
            data = encode(msg)
            self._pub(suffix).put(data)
            if self.recorder is not None:
                self.recorder.write(f"ronaf/{self.cell}/{suffix}", data, msg.t_source)
        return step

    def run(self, stop: threading.Event, realtime: RealtimeSettings | None = None) -> Stats:
        """Step the cell every period until ``stop``; ``realtime`` as in Streamer.run."""
        if realtime is None:
            return _run_periodic(self.tick, stop, self.sim.dt, self.stats)
        self.realtime = enter_realtime(realtime)
        try:
            return _run_periodic(self.tick, stop, self.sim.dt, self.stats)
        finally:
            leave_realtime(realtime)

    def poll(self) -> int:
        """Handle every queued setpoint (``polled`` nodes); returns how many there were."""
        n = 0
        while (sample := self._sub.try_recv()) is not None:
            self._on_setpoint(sample)
            n += 1
        return n

    def close(self) -> None:
        self._sub.undeclare()


def _weak(method):
    """A callback for zenoh that calls ``method`` while its object lives, without keeping it alive.
    zenoh may hold a declared callback after ``undeclare`` returns (its threads drop it later, or
    only with the session), and a bound method would keep the node with its corrector and ruckig's
    objects alive that long (at exit nanobind reports them as leaked)."""
    ref = weakref.WeakMethod(method)

    def call(arg) -> None:
        m = ref()
        if m is not None:
            m(arg)

    return call


def _polled_handler():
    """A FIFO channel for a polled subscriber. Large: a full channel blocks the publisher, which in
    a shared session is the polling thread itself."""
    return zenoh.handlers.FifoChannel(4096)


def lateness_summary(stats: Stats) -> dict:
    """Ticks, deadline misses and lateness (us) over the whole loop, and (``run_*``) over the ticks
    while a plan ran."""
    out = {}
    for prefix, lateness, misses in (("", stats.lateness, stats.deadline_misses), ("run_", stats.run_lateness, stats.run_deadline_misses)):
        lat = np.array(lateness) if lateness else np.zeros(1)
        out |= {f"{prefix}ticks": len(lateness), f"{prefix}deadline_misses": misses,
                f"{prefix}late_p50_us": float(np.percentile(lat, 50) * 1e6), f"{prefix}late_p99_us": float(np.percentile(lat, 99) * 1e6),
                f"{prefix}late_max_us": float(lat.max() * 1e6)}
    return out

