"""The streamer (next to the robot controller) subscribes tracker, F/T, robot state and control, runs the corrector every
cycle, publishes setpoints and status, and serves the plan and run queryables. It is thin, it decodes and validates messages,
hands them to the pure core and publishes what comes out. Bad messages are rejected, counted, and never stop it."""

from __future__ import annotations

import gc
import json
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import zenoh

from ronaf.compensation.online.corrector import Corrector
from ronaf.compensation.online.messages import ACTIVE, TERMINAL, MapUpdate
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.online.statemachine import OPERATOR_LOST
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.audit import Audit, requester_of
from ronaf.compensation.service.inputs import Latest, Sequencer
from ronaf.compensation.service.loop import Stats, count_tick_error, log, polled_handler, run_periodic, weak_callback
from ronaf.compensation.service.plans import PLAN_REQUEST_MAX, check_size, pack_plan, packed_arrays, plan_from_request
from ronaf.compensation.service.profiles import WireProfile
from ronaf.compensation.service.realtime import RealtimeSettings, collect_between_runs, enter_realtime, leave_realtime
from ronaf.compensation.service.recording import Recorder
from ronaf.compensation.service.wire import Command, Control, RobotState, Setpoint, State, Status, WireError, Wrench, decode, key
from ronaf.models.errors import RonafValueError
from ronaf.models.robot import Robot

CLOCKS = ("timer", "ft")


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
                 work_dir: str | Path | None = None, clock: str = "timer", polled: bool = False,
                 wire: WireProfile | None = None, plans_dir: str | Path | None = None, status_note: str = "",
                 authenticated: str = "", map_dir: str | Path | None = None) -> None:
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
        self.plans_dir = Path(plans_dir) if plans_dir is not None else None  # what plan requests may name
        self.status_note = status_note  # said with every status (e.g. that the wire is insecure)
        self._rec_said = False  # a failed recording said on the status
        self._closing = False
        self.audit = Audit(cell, recorder, authenticated)  # who asked for what
        self.map_dir = Path(map_dir) if map_dir is not None else None  # where a run's map.npz and map.png go
        self._next_map_t = -np.inf  # sensors' time of the next map update
        self._map_saved = False
        self.latest = Latest()
        self.lock = threading.Lock()
        self.stats = Stats()
        self.corrector: Corrector | None = None
        self.plan: StreamPlan | None = None
        self._command: Command | None = None
        self.last_setpoint: Setpoint | None = None
        self.last_status: Status | None = None
        self.on_load = None  # called with each plan loaded (e.g. to show its bed)
        self._robot_arrival: float | None = None
        self.link_gaps: list[float] = []  # s without the robot's state, each time it came back after its stale limit
        self._gap_s = config.limits.robot_stale_cycles * config.limits.dt
        # the operator's heartbeat (a HEARTBEAT control, ronaf stream's every 0.1 s), as an enabling
        # switch: a run started from another process goes on only while it comes
        self._operator_t = -np.inf  # time.monotonic() of the last one
        self._watch_operator = False  # the plan running was started (or resumed) from another process
        self._operator_lost = False  # said for this silence already
        self._seq = Sequencer()
        # the wire profile's names and encodings (ronaf's own by default); the plan and run
        # queryables are ronaf's on either profile
        self.wire = wire or WireProfile(cell=cell)
        self.port = self.wire.streamer_port(session)
        if recorder is not None:
            recorder.describe = self.port.channel
        self._inputs = {k: (role, body) for k, role, body in self.port.inputs}
        self._subs = [self.port.subscribe(k, role, body, polled_handler() if polled else weak_callback(self._on_input))
                      for k, role, body in self.port.inputs]
        self._pubs = dict(self.port.publishers)  # what the cycle puts to (a benchmark may wrap one)
        self._controls = self.port.declare_controls(weak_callback(self._on_service))
        self._robot_flags = 0  # on the ros2 profile: the robot's fault flags from ronaf's robot/state key
        if self.port.name == "ros2":  # the heartbeat comes on ronaf's control key on either profile, the robot's faults
            self._controls += [session.declare_subscriber(key(cell, *k), weak_callback(self._on_ronaf_key))  # on its state key
                               for k in (("control",), ("robot", "state"))]
        self.port.on_listeners_lost = weak_callback(self._on_listeners_lost)
        self._queryables = [session.declare_queryable(key(cell, "plan"), weak_callback(self._on_plan_query)),
                            session.declare_queryable(key(cell, "run"), weak_callback(self._on_run_query))]

    # --- inputs
    def _on_input(self, sample: zenoh.Sample) -> None:
        k = str(sample.key_expr)
        data = sample.payload.to_bytes()
        if self.recorder is not None:
            self.recorder.write(k, data)
        try:
            role, body = self._inputs[k]
            msg = self.port.decode(role, body, data, self.sensor_now())
        except WireError as e:
            self._reject(e.kind)
            return
        if isinstance(msg, Control):
            if msg.command == Command.HEARTBEAT:
                self._heartbeat()
                return
            command = self._checked_command(msg.command)
            self.audit("control", msg.command.name.lower(), command is not None,
                       "" if command is not None else "start refused", requester_of(sample.attachment))
            with self.lock:
                self._command = command
            return
        gap = None
        with self.lock:
            self.latest.take(msg)
            if isinstance(msg, RobotState):
                now = time.monotonic()
                if self._robot_arrival is not None and now - self._robot_arrival > self._gap_s:
                    gap = now - self._robot_arrival
                    self.link_gaps.append(gap)
                self._robot_arrival = now
        if gap is not None:
            self._say_gap(gap)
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
                    count_tick_error(self.stats, e)

    def command(self, command: Command) -> None:
        """Queue a control command for the next cycle from this process (the lockstep's and a test's
        way in): this process is the operator, no heartbeat is watched."""
        with self.lock:
            self._command = command
            if command in (Command.START, Command.RESUME):
                self._watch_operator = False

    def _heartbeat(self) -> None:
        with self.lock:
            self._operator_t = time.monotonic()
            self._operator_lost = False

    def _on_ronaf_key(self, sample: zenoh.Sample) -> None:
        """On the ros2 profile, ronaf's own keys: the operator's heartbeat (control) and the robot's
        fault flags (a bridge's RobotState on robot/state; its joints come on the joint-state topic)."""
        try:
            msg = decode(sample.payload.to_bytes())
        except WireError as e:
            self._reject(e.kind)
            return
        if isinstance(msg, Control) and msg.command == Command.HEARTBEAT:
            self._heartbeat()
        elif isinstance(msg, RobotState):
            with self.lock:
                self._robot_flags = msg.flags

    def _operator_refusal(self, command: Command) -> str | None:
        """Why a start or resume from another process is refused: no heartbeat of its client."""
        timeout = self.config.limits.operator_timeout
        if timeout is None or command not in (Command.START, Command.RESUME):
            return None
        if time.monotonic() - self._operator_t <= timeout:
            return None
        return (f"no heartbeat from the operator's client within the last {timeout * 1e3:.0f} ms (ronaf stream sends "
                f"one every 0.1 s on {key(self.cell, 'control')}; [safety] operator_timeout_ms = 0 turns the check off)")

    def _reject(self, kind: str) -> None:
        with self.lock:
            self.stats.rejected[kind] = self.stats.rejected.get(kind, 0) + 1

    def _start_refusal(self, command: Command) -> str | None:
        """Why a start is refused (on the ros2 profile: nobody subscribes to the setpoints), counted
        and logged; None for any other command, or a start that may go."""
        why = self.port.start_refusal() if command == Command.START else None
        why = why or self._operator_refusal(command)
        if why is not None:
            log.warning("%s refused: %s", command.name.lower(), why)
            self._reject("start_refused")
            self._say_refusal(command, why)
        elif command in (Command.START, Command.RESUME):
            self._watch_operator = self.config.limits.operator_timeout is not None
        return why

    def _say_gap(self, gap: float) -> None:
        """The robot's state came back after a gap (a lost link, a restarted router): counted, logged
        and said on the status; a run it paused goes on only on the operator's resume."""
        corr = self.corrector
        if corr is None or self._closing or corr.state.mode in (State.IDLE, State.FINISHED, State.STOPPED):
            return  # no run it could have disturbed: counted only
        text = (f"robot state back after {gap * 1e3:.0f} ms without it (gap {len(self.link_gaps)} of this streamer); "
                "a paused run goes on from where the robot stands on resume")
        log.warning(text)
        self._say_between_cycles(text)

    def _say_refusal(self, command: Command, why: str) -> None:
        """A refused command said on the status (its state unchanged), for the client that sent it."""
        self._say_between_cycles(f"{command.name.lower()} refused: {why}")

    def _say_between_cycles(self, text: str) -> None:
        """A status from outside the cycle (a callback's thread): the state as it is, no reason; between
        two cycles' puts (zenoh's publisher is not to be used from two threads), never once closing."""
        corr, t = self.corrector, self.sensor_now()
        if corr is None:
            return
        with self._tick_lock:
            if not self._closing:
                self._publish(Status(self._seq.next("status"), t or 0.0, corr.state.mode, 0, corr.state.index, text), t or 0.0)

    def _checked_command(self, command: Command) -> Command | None:
        """The command to queue: None when it is a start the profile refuses."""
        return None if self._start_refusal(command) is not None else command

    def _on_service(self, command: Command, requester: dict | None = None) -> tuple[bool, str]:
        """A start, pause, resume or stop service call: (success, message) for its response; the
        operator's heartbeat on the ros2 profile's heartbeat topic."""
        if command == Command.HEARTBEAT:
            self._heartbeat()
            return True, ""
        if command == Command.START and self.corrector is None:
            why = "no plan loaded (ronaf stream PLAN_DIR, or ronaf serve --plan DIR)"
        else:
            why = self._start_refusal(command)
        self.audit("service", command.name.lower(), why is None, why or "", requester or {})
        if why is not None:
            return False, why
        with self.lock:
            self._command = command
        return True, f"{command.name.lower()} queued for the next cycle"

    def _on_listeners_lost(self) -> None:
        """The setpoints' last subscriber went (the controller stopped listening): a running plan
        is paused (feed hold, then paused; resume when it listens again)."""
        c = self.corrector
        if c is not None and c.state.mode in ACTIVE:
            log.warning("the setpoints' last subscriber went: pausing the run")
            with self.lock:
                self._command = Command.PAUSE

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
            data = query.payload.to_bytes() if query.payload else b""
            check_size(data, PLAN_REQUEST_MAX, "plan request")
            try:
                req = json.loads(data.decode("utf-8")) if data else {}
            except (UnicodeDecodeError, json.JSONDecodeError) as e:
                raise RonafValueError(f"plan request is not JSON ({e})") from None
            out = plan_from_request(req, self.work_dir / f"plan-{int(time.time() * 1e3)}", self.plans_dir)
            self.audit("plan", str(req.get("shape", "mesh" if "mesh" in req else "dummy"))[:100], True, "",
                       requester_of(query.attachment))
            query.reply(query.key_expr, pack_plan(out, whole=True))
        except Exception as e:  # a bad request must never take the streamer down
            self._count_request("plan", e)
            self.audit("plan", "", False, str(e)[:200], requester_of(query.attachment))
            query.reply_err(json.dumps({"ok": False, "error": str(e)}).encode())
        finally:
            query.drop()  # the reply is final now, whatever still refers to the query

    def _count_request(self, what: str, e: Exception) -> None:
        log.warning("%s request refused: %s", what, str(e))  # the text: a kept record must not keep the query alive
        self._reject(f"{what}_request")

    def _on_run_query(self, query: zenoh.Query) -> None:
        try:
            if self.corrector is not None and self.corrector.state.mode in ACTIVE:
                raise RonafValueError("a plan is running: stop it first")
            data = query.payload.to_bytes() if query.payload else b""
            packed = packed_arrays(data)
            where = self.work_dir / f"run-{int(time.time() * 1e3)}"
            from ronaf.compensation.service.plans import unpack_plan  # for CSV files (an edited plan)
            self.load(StreamPlan.from_packed(*packed, where) if packed is not None else  # read in memory
                      StreamPlan.from_dir(unpack_plan(data, where)))
            self.audit("run", f"{self.plan.n} setpoints", True, "", requester_of(query.attachment))
            query.reply(query.key_expr, json.dumps({"ok": True, "rows": self.plan.n, "duration_s": self.plan.duration}).encode())
        except Exception as e:
            self._count_request("run", e)
            self.audit("run", "", False, str(e)[:200], requester_of(query.attachment))
            query.reply_err(json.dumps({"ok": False, "error": str(e)}).encode())
        finally:
            query.drop()

    def warm_up(self) -> None:
        """Compile (or load) every kernel a run's cycle uses before any plan comes, on a short
        synthetic plan at the robot's nominal pose (a tenth of a second from the cache), so that
        loading a plan costs only reading it."""
        q0 = self.robot.nominal_q
        X_WI = self.robot.X_WT(q0)
        n, dt = 64, self.config.limits.dt
        t = np.arange(n) * dt
        p_I = np.column_stack([np.linspace(0.0, 1e-4, n), np.zeros(n), np.zeros(n)])
        plan = StreamPlan(t=t, p_I=p_I, p_cmd_I=p_I.copy(), F_I=np.zeros((n, 3)), q=np.tile(q0, (n, 1)), X_WI=X_WI,
                          model=self.config.model, dt=dt)
        Corrector(plan, self.robot, self.config).warm_up()

    def load(self, plan: StreamPlan) -> None:
        """Take a plan for the next start; a plan whose joints leave the robot's limits is refused
        (FileFormatError naming the setpoint) before anything moves."""
        from ronaf.compensation.precomp.plandir import joints_fault
        from ronaf.models.errors import FileFormatError

        fault = joints_fault(plan.q, plan.t, self.robot.q_min, self.robot.q_max)
        if fault is not None:
            raise FileFormatError(f"the plan ({plan.shape}), {fault}")
        corrector = Corrector(plan, self.robot, self.config)  # built outside the lock: ticks go on meanwhile
        corrector.warm_up()  # no cycle of the run waits for a kernel to compile
        with self.lock:
            self.plan, self.corrector = plan, corrector
            self._next_map_t, self._map_saved = -np.inf, False
        if self.on_load is not None:
            self.on_load(plan)
        # the plan and the corrector live for the whole run: move them out of the cyclic collector's
        # reach, so its full scans during the run stay short (the plan before is freed by its
        # reference count, frozen or not: it is in no cycle); its memory is handed back to the OS
        collect_between_runs()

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
            t = now if now is not None else self.sensor_now()
            if corr is None or t is None:  # no cycle yet (no plan, or no robot state): a command waits for one
                return None
            cmd, self._command = self._command, None
            ft, robot, tracker = self.latest.ft, self.latest.robot, dict(self.latest.tracker)
            if robot is not None and self._robot_flags and not robot.flags:
                robot = replace(robot, flags=self._robot_flags)
            age = time.monotonic() - self._operator_t
            if cmd is None and self._watch_operator and not self._operator_lost and \
                    age > self.config.limits.operator_timeout and corr.state.mode in ACTIVE:
                cmd, self._operator_lost = OPERATOR_LOST, True
                log.warning("no heartbeat from the operator's client for %.0f ms: pausing the run", age * 1e3)
        try:
            out = corr.step(t, ft, tracker, robot, cmd, operator_age=age)
        except Exception as e:  # noqa: BLE001 - any error in a cycle ends in a safe state, never a running stream
            log.error("cycle at t = %.3f s failed; the stream goes to a safe state", t, exc_info=e)
            count_tick_error(self.stats, e)
            out = corr.fault(t, e)
        self.stats.ticks += 1
        rec = self.recorder
        if rec is not None and rec.error is not None and not self._rec_said:  # said once, and with every status after
            self._rec_said = True
            self.status_note = "; ".join(x for x in (self.status_note, rec.error) if x)
            self._publish(Status(self._seq.next("status"), t, corr.state.mode, 0, out.index, rec.error), t)
        for state, reason, text in out.events:
            note = f" [{self.status_note}]" if self.status_note else ""
            self._publish(Status(self._seq.next("status"), t, state, int(reason), out.index, text + note), t)
        if not out.sent:
            self.stats.refused += 1
            return None
        sp = Setpoint(self._seq.next("setpoint"), t, out.index, out.state, out.q, out.p_cmd_W)
        self._publish(sp, t)
        self.stats.sent += 1
        try:
            self._publish_map(corr, t, out)
        except Exception as e:  # noqa: BLE001 - the map is not worth a cycle: logged, counted
            log.error("map update at t = %.3f s failed: %s", t, e)
            self._reject("map_update")
        return sp

    def _publish_map(self, corr: Corrector, t: float, out) -> None:
        """Every [breakthrough] map_period, and at a state change, the map's cells changed since the
        last update; the whole map saved (map.npz, map.png in ``map_dir``) when a run ends."""
        if t >= self._next_map_t or out.events:
            self._next_map_t = t + self.config.breakthrough.map_period
            pts = corr.map.take_changes()
            if len(pts):
                self._publish(MapUpdate(self._seq.next("map"), t, pts), t)
        if self.map_dir is not None and corr.state.mode in TERMINAL and not self._map_saved:
            self._map_saved = True
            from ronaf.compensation.online.localmap import save_map

            threading.Thread(target=save_map, args=(corr.map.arrays(), self.map_dir, f"local map ({self.cell})", log),
                             daemon=True, name="ronaf-map").start()

    def _publish(self, msg: Setpoint | Status | MapUpdate, t: float) -> None:
        if isinstance(msg, Setpoint):
            self.last_setpoint = msg
        elif isinstance(msg, Status):
            self.last_status = msg
        for role, data in self.port.outputs(msg):
            pub = self._pubs[role]
            pub.put(data)
            if self.recorder is not None:
                self.recorder.write(self.port.keys[role], data, t)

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
            return run_periodic(self._watchdog_tick, stop, dt or self.config.limits.dt, self.stats, active=active)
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
            return run_periodic(self._watchdog_tick, stop, dt or self.config.limits.dt, self.stats, between_runs, active)
        finally:
            leave_realtime(realtime)

    def shown(self):
        """(commanded burr, estimated burr, status text) of the latest cycle in the plan's implant
        frame (m), or None before a plan runs: what ``SlicerFeed`` shows."""
        sp, c, st = self.last_setpoint, self.corrector, self.last_status
        if sp is None or c is None:
            return None
        text = f"{st.state.name.lower()}: {st.text}" if st is not None else "idle"
        return c.X_IW[:3, :3] @ sp.p_cmd_W + c.X_IW[:3, 3], c.state.p_est_I, text

    def close(self) -> None:
        self._closing = True  # a callback still running says nothing more
        for s in self._subs:
            s.undeclare()
        for q in self._queryables + self._controls:
            q.undeclare()
        with self._tick_lock:  # no put of a callback's status in flight on a publisher being undeclared
            self.port.close()
        gc.unfreeze()  # what load() froze may be collected again
