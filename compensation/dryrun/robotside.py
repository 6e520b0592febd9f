"""The robot side of a wall-clock dry run: the simulated cell on the wire as its robot (``ronaf sim``
does the same), or behind a real controller's interface with ronaf's bridge in front of it (KUKA
RSI, Staubli VAL3: sim.controllers and drivers), so a user sees the whole chain before the arm."""

from __future__ import annotations

from dataclasses import dataclass, field

ROBOTS = ("rsi", "staubli")


@dataclass
class RobotSide:
    """What runs on the robot's side: ``loops`` each take the stop event (one thread each); ``close``
    ends what they opened; ``said`` what the bridge said."""

    loops: list = field(default_factory=list)
    closers: list = field(default_factory=list)
    said: list = field(default_factory=list)

    def close(self) -> None:
        for c in reversed(self.closers):
            c()


def robot_side(robot: str | None, node, session, wire, cell_name: str, hold_cycles: int) -> RobotSide:
    """``node`` (a SimNode) on its own, or behind ``robot`` ("rsi", "staubli") played by the cell with
    the bridge in front of it, on ``session`` (a session of its own, as the bridge's process has);
    ``hold_cycles``: the robot side's watchdog."""
    side = RobotSide()
    if robot is None:
        side.loops.append(node.run)
        return side
    if robot not in ROBOTS:
        from ronaf.models.errors import RonafValueError

        raise RonafValueError(f"--robot {robot!r}: one of {', '.join(ROBOTS)}")
    from ronaf.compensation.drivers.robotlink import RobotOut, SetpointInbox

    port = wire.sim_port(session, "robot")
    inbox, out = SetpointInbox(port), RobotOut(session, port, cell_name)
    side.closers += [port.close, out.close, inbox.close]
    say = side.said.append
    dt = node.sim.dt
    if robot == "rsi":
        from ronaf.compensation.drivers.rsi import RsiBridge, open_socket
        from ronaf.compensation.sim.controllers import SimRsiController

        sock = open_socket(0, "127.0.0.1")
        controller = SimRsiController(node, sock.getsockname())
        bridge = RsiBridge(sock, inbox, out, hold_cycles=hold_cycles, cycle_s=dt, log=say)
        side.closers += [sock.close, controller.close]
    else:
        from ronaf.compensation.drivers.staubli import StaubliBridge
        from ronaf.compensation.sim.controllers import SimVal3Server

        controller = SimVal3Server(node)
        bridge = StaubliBridge("127.0.0.1", inbox, out, controller.motion_port, controller.state_port, dt=dt,
                               hold_s=hold_cycles * dt, v_max=node.sim.robot.v_max, log=say)
        side.closers.append(controller.close)
    side.loops += [bridge.run, controller.run]
    side.bridge, side.controller = bridge, controller
    return side
