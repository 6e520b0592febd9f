"""Calibration from the live streams of a cell (either wire profile): the samples of a pivot, the
landmarks of a patient registration and the pose pairs of a robot-tracker registration, taken as
the tracker and the robot report them. The fits are the file-based commands' (calibration/).

Messages arrive on zenoh's threads into a queue; each procedure drains it on the caller's thread,
says what it is waiting for through ``say``, and gives up after ``timeout_s`` with a message.
"""

from __future__ import annotations

import queue
import time

import numpy as np

from ronaf.compensation.calibration.collect import StillTaker
from ronaf.compensation.calibration.pivot import angular_spread_deg
from ronaf.compensation.calibration.registration import paired_point
from ronaf.compensation.online.messages import RobotState, TrackerPose
from ronaf.compensation.service.profiles import Listener
from ronaf.models.errors import CalibrationError
from ronaf.models.poses import invert_pose

FRESH_S = 0.1  # two bodies' poses pair up when their source times are this close (s)
MISPLACED = 10e-3  # m: from the fourth landmark on, a take this far from where the others put it is refused


class LiveFeed:
    """The newest tracker poses and robot state of a cell, queued for one procedure at a time."""

    def __init__(self, session, wire, bodies, robot: bool = False) -> None:
        self.q: queue.Queue = queue.Queue(maxsize=100_000)
        self.latest: dict[str, TrackerPose] = {}
        self.robot: RobotState | None = None
        self.listener = Listener(session, wire, self._put, bodies=bodies, robot=robot)

    def _put(self, msg) -> None:
        try:
            self.q.put_nowait(msg)
        except queue.Full:
            pass

    def next(self, timeout: float):
        """The next message (TrackerPose or RobotState), also kept as the latest; None on timeout."""
        try:
            msg = self.q.get(timeout=timeout)
        except queue.Empty:
            return None
        if isinstance(msg, TrackerPose):
            self.latest[msg.body] = msg
        else:
            self.robot = msg
        return msg

    def close(self) -> None:
        self.listener.close()


def pivot_poses(feed: LiveFeed, body: str, seconds: float, say, report_s: float = 1.0) -> np.ndarray:
    """The visible poses X_OB (N, 4, 4; m) of ``body`` over ``seconds``, saying every ``report_s``
    how many there are and how far they turn about two axes (a pivot needs 15 degrees or more)."""
    poses, t_end, t_say = [], time.monotonic() + seconds, time.monotonic() + report_s
    while (now := time.monotonic()) < t_end:
        msg = feed.next(0.05)
        if isinstance(msg, TrackerPose) and msg.body == body and msg.visible:
            poses.append(msg.X().copy())
        if now >= t_say:
            t_say += report_s
            spread = angular_spread_deg(np.array(poses)[:, :3, :3]) if len(poses) >= 3 else 0.0
            say(f"{len(poses):5d} poses of {body}, turned {spread:5.1f} deg about two axes, {t_end - now:4.0f} s left")
    if len(poses) < 10:
        raise CalibrationError(f"only {len(poses)} poses of the {body} came in {seconds:g} s: is it seen by the tracker "
                               "and is the tracker driver publishing?")
    return np.array(poses)


def landmarks_in_drb(feed: LiveFeed, tip_P: np.ndarray, landmarks_I: np.ndarray, say, timeout_s: float = 120.0,
                     taker: StillTaker | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each landmark touched with the pointer in turn, taken when the tip holds still in the patient
    DRB's frame D (``StillTaker``): (the tips in D (N, 3; m), the DRB's mean pose X_OD over the takes).
    From the fourth on, a still point farther than MISPLACED from where the first ones put the
    landmark is refused (a pause on the way, or the wrong landmark)."""
    tip = np.append(np.asarray(tip_P, float), 1.0)
    P_D, X_OD = [], []
    t = taker or StillTaker()  # one for all: after a take the tip must move away before the next
    for i, p_I in enumerate(np.asarray(landmarks_I, float)):
        say(f"landmark {i + 1}/{len(landmarks_I)} at {p_I[0] * 1e3:.1f}, {p_I[1] * 1e3:.1f}, {p_I[2] * 1e3:.1f} mm (I): "
            "touch it with the pointer and hold still")
        t_end = time.monotonic() + timeout_s
        while True:
            if time.monotonic() > t_end:
                raise CalibrationError(f"landmark {i + 1} was not taken in {timeout_s:g} s (the pointer and the patient "
                                       "reference must both be seen, the tip still within 0.25 mm for 0.5 s)")
            msg = feed.next(0.05)
            if not (isinstance(msg, TrackerPose) and msg.body == "pointer"):
                continue
            drb = feed.latest.get("patient")
            if not (msg.visible and drb is not None and drb.visible and abs(drb.t_source - msg.t_source) < FRESH_S):
                t.lost()
                continue
            p_D = (invert_pose(drb.X()) @ msg.X() @ tip)[:3]
            got = t.add(msg.t_source, p_D)
            if got is not None and len(P_D) >= 3:  # where the landmarks so far put this one
                X_DI = paired_point(np.array(P_D), np.asarray(landmarks_I, float)[:len(P_D)]).X_AB
                miss = float(np.linalg.norm(got - (X_DI[:3, :3] @ p_I + X_DI[:3, 3])))
                if miss > MISPLACED:
                    say(f"  that point is {miss * 1e3:.0f} mm from where landmark {i + 1} should be: not taken, "
                        f"touch landmark {i + 1}")
                    t.armed = True
                    got = None
            if got is not None:
                P_D.append(got)
                X_OD.append(drb.X().copy())
                say(f"landmark {i + 1} taken: {got[0] * 1e3:.2f}, {got[1] * 1e3:.2f}, {got[2] * 1e3:.2f} mm in D")
                break
    return np.array(P_D), _mean_pose(np.array(X_OD))


def robot_tracker_pairs(feed: LiveFeed, robot, X_MT: np.ndarray, n: int, say, timeout_s: float = 300.0,
                        taker: StillTaker | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``n`` poses of the robot, each taken when the arm and the tool marker hold still: (burr
    centres in W by the kinematics (n, 3), the same in O through the tool marker and X_MT (n, 3))."""
    t = taker or StillTaker(tolerance=0.3e-3, move_away=10e-3)
    P_W, P_O = [], []
    say(f"move the robot to {n} poses spread over the workspace, the tool marker seen; hold each still for a second")
    t_end = time.monotonic() + timeout_s
    while len(P_W) < n:
        if time.monotonic() > t_end:
            raise CalibrationError(f"{len(P_W)} of {n} robot poses taken in {timeout_s:g} s")
        msg = feed.next(0.05)
        if not (isinstance(msg, TrackerPose) and msg.body == "tool"):
            continue
        r = feed.robot
        if not msg.visible or r is None or abs(r.t_source - msg.t_source) > FRESH_S:
            t.lost()
            continue
        p_W = robot.X_WT(r.q)[:3, 3]
        p_O = (msg.X() @ X_MT)[:3, 3]
        got = t.add(msg.t_source, np.concatenate([p_W, p_O]))
        if got is not None:
            P_W.append(got[:3])
            P_O.append(got[3:])
            say(f"pose {len(P_W)}/{n} taken: burr at {got[0] * 1e3:.1f}, {got[1] * 1e3:.1f}, {got[2] * 1e3:.1f} mm (W)")
    return np.array(P_W), np.array(P_O)


def _mean_pose(X: np.ndarray) -> np.ndarray:
    """The chordal mean of poses (N, 4, 4)."""
    U, _, Vt = np.linalg.svd(X[:, :3, :3].mean(axis=0))
    M = np.eye(4)
    M[:3, :3] = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    M[:3, 3] = X[:, :3, 3].mean(axis=0)
    return M
