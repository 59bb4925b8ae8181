"""A scripted, open-loop transfer-cube policy in end-effector space.

The right arm picks the cube up and carries it to a meeting point above the table centre; the left
arm comes in, closes on the cube, and the right arm lets go. Each arm follows a table of timed
waypoints ``(t, xyz, quat wxyz, gripper)``; between two waypoints the pose and the gripper opening
are interpolated linearly, component by component (the quaternion is not renormalised: the
weld constraint only needs a nearby orientation, and consecutive waypoints are close).

The timings and offsets follow the reference description of the ACT scripted demonstrations
(``formats.md`` §4.2). The policy is a plain function of time once its waypoints are built from
the cube position it *believes* (which noise options can perturb).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ldp_data.sim.aloha.scene import MOCAP_START_LEFT, MOCAP_START_RIGHT

MEET_XYZ = np.array([0.0, 0.5, 0.25])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of two wxyz quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_axis_angle(axis: tuple[float, float, float], degrees: float) -> np.ndarray:
    """The wxyz quaternion of a rotation by ``degrees`` about the unit ``axis``."""
    half = np.deg2rad(degrees) / 2.0
    return np.concatenate([[np.cos(half)], np.sin(half) * np.asarray(axis, dtype=float)])


@dataclass(frozen=True)
class Waypoint:
    t: int
    xyz: np.ndarray
    quat: np.ndarray
    gripper: float  # normalised opening, 0 closed .. 1 open


class WaypointTrajectory:
    """Piecewise-linear interpolation through timed waypoints; held constant after the last."""

    def __init__(self, waypoints: list[Waypoint]) -> None:
        self.waypoints = sorted(waypoints, key=lambda w: w.t)
        self._t = np.array([w.t for w in self.waypoints], dtype=float)
        self._v = np.stack([np.concatenate([w.xyz, w.quat, [w.gripper]]) for w in self.waypoints])

    def __call__(self, t: float) -> np.ndarray:
        """The 8-vector ``[xyz, quat, gripper]`` commanded at time step ``t``."""
        if t <= self._t[0]:
            return self._v[0].copy()
        if t >= self._t[-1]:
            return self._v[-1].copy()
        k = int(np.searchsorted(self._t, t, side="right")) - 1
        frac = (t - self._t[k]) / (self._t[k + 1] - self._t[k])
        return (1.0 - frac) * self._v[k] + frac * self._v[k + 1]


class TransferCubePolicy:
    """Both arms' waypoint tables for one episode, built from the believed cube position."""

    def __init__(
        self,
        box_xyz: np.ndarray,
        start_left: np.ndarray = MOCAP_START_LEFT,
        start_right: np.ndarray = MOCAP_START_RIGHT,
    ) -> None:
        box = np.asarray(box_xyz, dtype=float)[:3]
        meet = MEET_XYZ
        pick_quat = quat_mul(start_right[3:], quat_axis_angle((0, 1, 0), -60.0))
        meet_left_quat = quat_axis_angle((1, 0, 0), 90.0)
        identity = np.array([1.0, 0.0, 0.0, 0.0])

        def wp(t: int, xyz: np.ndarray, quat: np.ndarray, g: float) -> Waypoint:
            return Waypoint(t, np.asarray(xyz, dtype=float), np.asarray(quat, dtype=float), g)

        self.right = WaypointTrajectory(
            [
                wp(0, start_right[:3], start_right[3:], 0.0),
                wp(90, box + [0, 0, 0.08], pick_quat, 1.0),  # above the cube, open
                wp(130, box + [0, 0, -0.015], pick_quat, 1.0),  # down around it
                wp(170, box + [0, 0, -0.015], pick_quat, 0.0),  # close
                wp(200, meet + [0.05, 0, 0], pick_quat, 0.0),  # lift towards the meeting point
                wp(220, meet, pick_quat, 0.0),
                wp(310, meet, pick_quat, 1.0),  # let go once the left hand holds it
                wp(360, meet + [0.1, 0, 0], pick_quat, 1.0),  # back away
                wp(400, meet + [0.1, 0, 0], pick_quat, 1.0),
            ]
        )
        self.left = WaypointTrajectory(
            [
                wp(0, start_left[:3], start_left[3:], 0.0),
                wp(100, meet + [-0.1, 0, -0.02], meet_left_quat, 1.0),  # wait beside the meeting point
                wp(260, meet + [0.02, 0, -0.02], meet_left_quat, 1.0),  # move in, open
                wp(310, meet + [0.02, 0, -0.02], meet_left_quat, 0.0),  # close on the cube
                wp(360, meet + [-0.1, 0, -0.02], identity, 0.0),  # carry it away
                wp(400, meet + [-0.1, 0, -0.02], identity, 0.0),
            ]
        )

    def __call__(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """``(left, right)`` 8-vectors ``[xyz, quat wxyz, gripper]`` for time step ``t``."""
        return self.left(t), self.right(t)
