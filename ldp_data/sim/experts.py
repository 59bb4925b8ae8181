"""Scripted experts for Lift, PickPlaceCan and NutAssemblySquare.

Each expert is a small state machine of waypoints driven through the OSC_POSE *delta* interface
(action = ``[dx, dy, dz, dax, day, daz, gripper]`` in [-1, 1], scaled by the controller to at
most 5 cm and 0.5 rad per step; gripper -1 open, +1 closed). Positions come from the
observation dict (``robot0_eef_pos``, ``cube_pos``, ``Can_pos``, ``SquareNut_*``) and fixed goal
locations (bin, peg) from the env once per episode in :meth:`bind`. The randomisation is the
env's own initial-state sampling: reset the env with a seed and the expert follows the objects.

Failures on purpose (:class:`Perturbation`): Gaussian action noise, a grasp point offset from the
object, and an early release of the gripper — the failure modes of an under-trained policy —
plus idle time (a still head, random pauses), as in hesitant teleoperation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ldp_data.errors import SimError

POS_SCALE = 0.05  # metres per unit action (OSC_POSE output_max)
ROT_SCALE = 0.5  # radians per unit action


@dataclass
class Perturbation:
    """How a noisy expert goes wrong (all off by default)."""

    action_noise_std: float = 0.0  # Gaussian std added to the 6 arm dims of every action
    grasp_offset: float = 0.0  # metres: grasp target moved this far in a random xy direction
    early_release_prob: float = 0.0  # chance per episode of opening the gripper while carrying
    idle_head: int = 0  # steps of standing still (zero arm action) before starting
    pause_prob: float = 0.0  # chance per step of stopping for ``pause_steps`` (a hesitating operator)
    pause_steps: int = 0

    @classmethod
    def noisy_default(cls) -> Perturbation:
        """The ``scripted-noisy`` preset: enough to fail about half the time on Lift."""
        return cls(action_noise_std=0.2, grasp_offset=0.025, early_release_prob=0.3)


def _quat2mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of an (x, y, z, w) quaternion."""
    x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rotvec(r: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a rotation matrix."""
    cos = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    s = np.linalg.norm(axis)
    if s < 1e-9:  # angle close to pi
        w, v = np.linalg.eigh((r + np.eye(3)) / 2)
        axis = v[:, int(np.argmax(w))]
        return axis * angle
    return axis / s * angle


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _yaw(r: np.ndarray) -> float:
    return float(np.arctan2(r[1, 0], r[0, 0]))


def _wrap(a: float, period: float) -> float:
    """``a`` wrapped into [-period/2, period/2)."""
    return float((a + period / 2) % period - period / 2)


@dataclass
class Waypoint:
    name: str
    pos: np.ndarray  # target eef position
    grip: float  # -1 open, +1 closed
    tol: float = 0.01  # position tolerance (m) to move on
    hold: int = 0  # extra steps to stay once reached (gripper closing/opening)
    max_steps: int = 80  # give up waiting and move on (keeps a stuck expert moving)
    speed: float = 1.0  # largest position action (1.0 = 5 cm per step)


class ScriptedExpert:
    """Base class: follows waypoints from :meth:`plan` with a P-controller on position and yaw."""

    env_names: tuple[str, ...] = ()
    gain = 1.0  # action per (POS_SCALE metres of error)

    def __init__(self, perturbation: Perturbation | None = None, seed: int | None = None) -> None:
        self.perturbation = perturbation or Perturbation()
        self.rng = np.random.default_rng(seed)
        self.env: Any = None
        self._reset_state()

    # -- Policy protocol ---------------------------------------------------------------------
    def bind(self, env: Any) -> None:
        """Called by the rollout loop once per episode, after the env reset."""
        name = env.spec.env_name
        if self.env_names and name not in self.env_names:
            raise SimError(
                f"scripted expert {type(self).__name__} drives {', '.join(self.env_names)}, not {name}"
            )
        self.env = env

    def seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        self._reset_state()

    def act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        if self._plan is None:
            self._start(obs)
        p = self.perturbation
        if self._pause_left == 0 and p.pause_prob > 0 and p.pause_steps > 0 and self.rng.uniform() < p.pause_prob:
            self._pause_left = p.pause_steps
        if self._pause_left > 0:  # standing still: the plan does not advance
            self._pause_left -= 1
            still = np.zeros(7)
            still[6] = self._grip
            return still[None, :]
        action = self._control(obs)
        self._grip = float(action[6])
        if p.action_noise_std > 0:
            action[:6] += self.rng.normal(0.0, p.action_noise_std, size=6)
        return np.clip(action, -1.0, 1.0)[None, :]

    # -- machinery ---------------------------------------------------------------------------
    def _reset_state(self) -> None:
        self._plan: list[Waypoint] | None = None
        self._i = 0
        self._steps_in = 0
        self._held = 0
        self._target_rot: np.ndarray | None = None
        self._release_at: int | None = None
        self._t = 0
        self._pause_left = 0
        self._grip = -1.0

    def _start(self, obs: dict[str, np.ndarray]) -> None:
        p = self.perturbation
        self._grasp_offset = np.zeros(3)
        if p.grasp_offset > 0:
            a = self.rng.uniform(0, 2 * np.pi)
            self._grasp_offset[:2] = p.grasp_offset * np.array([np.cos(a), np.sin(a)])
        self._early_release = bool(self.rng.uniform() < p.early_release_prob)
        self._pause_left = max(0, int(p.idle_head))
        self._target_rot = self.grasp_rotation(obs)
        self._plan = self.plan(obs)

    def grasp_rotation(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The eef orientation to keep (default: the current one)."""
        return _quat2mat(obs["robot0_eef_quat"])

    def plan(self, obs: dict[str, np.ndarray]) -> list[Waypoint]:
        raise NotImplementedError

    def update_waypoint(self, wp: Waypoint, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Hook: recompute a waypoint's target from the current obs (objects move)."""
        return wp.pos

    def _control(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        assert self._plan is not None
        eef = obs["robot0_eef_pos"]
        wp = self._plan[min(self._i, len(self._plan) - 1)]
        target = self.update_waypoint(wp, obs)
        err = target - eef
        reached = np.linalg.norm(err) < wp.tol
        self._steps_in += 1
        if self._i < len(self._plan) - 1 and (reached or self._steps_in > wp.max_steps):
            if self._held >= wp.hold:
                self._i += 1
                self._steps_in = 0
                self._held = 0
            else:
                self._held += 1
        action = np.zeros(7)
        action[:3] = np.clip(self.gain * err / POS_SCALE, -wp.speed, wp.speed)
        cur = _quat2mat(obs["robot0_eef_quat"])
        assert self._target_rot is not None
        rot_err = _rotvec(self._target_rot @ cur.T)
        action[3:6] = np.clip(rot_err / ROT_SCALE, -1.0, 1.0)
        grip = wp.grip
        if self._early_release and wp.grip > 0 and wp.name in self.carry_phases:
            if self._release_at is None:
                self._release_at = int(self.rng.integers(1, 8))
            if self._steps_in >= self._release_at:
                grip = -1.0
        action[6] = grip
        self._t += 1
        return action

    carry_phases: tuple[str, ...] = ("lift",)


class LiftExpert(ScriptedExpert):
    """Lift: above the cube, down, close, up 20 cm."""

    env_names = ("Lift",)
    carry_phases = ("lift",)

    def grasp_rotation(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        cur = _quat2mat(obs["robot0_eef_quat"])
        cube = _quat2mat(obs["cube_quat"])
        turn = _wrap(_yaw(cube) - _yaw(cur), np.pi / 2)  # a cube looks the same every 90 degrees
        return _rot_z(turn) @ cur

    def plan(self, obs: dict[str, np.ndarray]) -> list[Waypoint]:
        cube = obs["cube_pos"].copy() + self._grasp_offset
        return [
            Waypoint("above", cube + [0, 0, 0.08], -1.0, tol=0.015),
            Waypoint("descend", cube + [0, 0, -0.003], -1.0, tol=0.008, max_steps=50),
            Waypoint("grasp", cube + [0, 0, -0.003], 1.0, tol=1.0, hold=8),
            Waypoint("lift", cube + [0, 0, 0.22], 1.0, tol=0.01, max_steps=200),
        ]


class CanExpert(ScriptedExpert):
    """PickPlaceCan: grasp the can from above, carry it over its bin, lower, release."""

    env_names = ("PickPlaceCan",)
    carry_phases = ("lift", "carry")

    def bind(self, env: Any) -> None:
        super().bind(env)
        e = env.env
        self._bin = np.array(e.target_bin_placements[e.object_to_id["can"]], dtype=np.float64)

    def plan(self, obs: dict[str, np.ndarray]) -> list[Waypoint]:
        can = obs["Can_pos"].copy() + self._grasp_offset
        high = max(can[2], self._bin[2]) + 0.2
        drop = self._bin + [0, 0, 0.12]
        return [
            Waypoint("above", np.r_[can[:2], can[2] + 0.1], -1.0, tol=0.015),
            Waypoint("descend", can + [0, 0, 0.0], -1.0, tol=0.008, max_steps=50),
            Waypoint("grasp", can + [0, 0, 0.0], 1.0, tol=1.0, hold=10),
            Waypoint("lift", np.r_[can[:2], high], 1.0, tol=0.02, max_steps=80),
            Waypoint("carry", np.r_[drop[:2], high], 1.0, tol=0.02, max_steps=120),
            Waypoint("lower", drop, 1.0, tol=0.015, max_steps=60),
            Waypoint("release", drop, -1.0, tol=1.0, hold=8),
            Waypoint("retreat", drop + [0, 0, 0.15], -1.0, tol=0.01, max_steps=200),
        ]


class SquareExpert(ScriptedExpert):
    """NutAssemblySquare: grasp the nut's handle, bring the nut over the square peg, drop it."""

    env_names = ("NutAssemblySquare",)
    carry_phases = ("lift", "carry")

    def bind(self, env: Any) -> None:
        super().bind(env)
        e = env.env
        self._peg = np.array(e.sim.data.body_xpos[e.peg1_body_id], dtype=np.float64)
        self._table_z = float(e.table_offset[2])
        self._peg_yaw = _yaw(np.array(e.sim.data.body_xmat[e.peg1_body_id]).reshape(3, 3))

    def _handle(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """The grasp point: on the handle, 6.5 cm out from the nut's centre (the handle's free
        part runs from 4.4 to 7.9 cm; its site at 5.4 cm is too close to the ring for the
        finger pads)."""
        r = _quat2mat(obs["SquareNut_quat"])
        return np.asarray(obs["SquareNut_pos"], dtype=np.float64) + 0.065 * r[:, 0]

    def grasp_rotation(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        # fingers close across the handle: turn the gripper to the nut's yaw (handle symmetric by pi)
        cur = _quat2mat(obs["robot0_eef_quat"])
        nut = _quat2mat(obs["SquareNut_quat"])
        turn = _wrap(_yaw(nut) - _yaw(cur), np.pi)
        return _rot_z(turn) @ cur

    def plan(self, obs: dict[str, np.ndarray]) -> list[Waypoint]:
        handle = self._handle(obs) + self._grasp_offset
        self._turned = False
        high = self._table_z + 0.25
        nut_low = np.r_[self._peg[:2], self._table_z + 0.03]  # targets for the nut's centre
        return [
            Waypoint("above", handle + [0, 0, 0.1], -1.0, tol=0.005),
            Waypoint("descend", handle, -1.0, tol=0.01, max_steps=60, speed=0.6),
            Waypoint("grasp", handle, 1.0, tol=1.0, hold=10),
            Waypoint("lift", np.r_[handle[:2], high], 1.0, tol=0.02, max_steps=80),
            Waypoint("carry", np.r_[self._peg[:2], high], 1.0, tol=0.006, max_steps=150),
            Waypoint("align", np.r_[self._peg[:2], self._table_z + 0.18], 1.0, tol=0.003, max_steps=60, speed=0.3),
            Waypoint("lower", nut_low, 1.0, tol=0.01, max_steps=100, speed=0.3),
            Waypoint("release", nut_low, -1.0, tol=1.0, hold=8),
            Waypoint("retreat", np.r_[self._peg[:2], high], -1.0, tol=0.01, max_steps=200),
        ]

    def update_waypoint(self, wp: Waypoint, obs: dict[str, np.ndarray]) -> np.ndarray:
        if wp.name in ("above", "descend"):
            # the nut may still be settling after the reset: follow its handle until grasped
            handle = self._handle(obs) + self._grasp_offset
            wp.pos = handle + [0, 0, 0.1 if wp.name == "above" else 0.0]
            if wp.name == "descend":
                self._plan[self._i + 1].pos = wp.pos.copy()  # type: ignore[index]
            return wp.pos
        if wp.name in ("carry", "align", "lower", "release"):
            if not self._turned:
                # turn the held nut so its square hole lines up with the square peg
                # (any quarter turn fits; prefer the handle towards the robot, where the arm
                # has reach to spare, without twisting the wrist more than ~95 degrees)
                nut_yaw = _yaw(_quat2mat(obs["SquareNut_quat"]))
                base = _wrap(self._peg_yaw - nut_yaw, np.pi / 2)
                turns = [base + k * np.pi / 2 for k in range(-2, 3) if abs(base + k * np.pi / 2) <= 1.65]
                turn = min(turns, key=lambda a: np.cos(nut_yaw + a))
                assert self._target_rot is not None
                self._target_rot = _rot_z(turn) @ self._target_rot
                # where the nut will sit relative to the gripper once turned
                self._nut_offset = _rot_z(turn) @ (obs["SquareNut_pos"] - obs["robot0_eef_pos"])
                self._turned = True
            if wp.name == "carry":
                offset = self._nut_offset
            else:  # close in on the peg from the live offset once the turn is done
                offset = obs["SquareNut_pos"] - obs["robot0_eef_pos"]
            target = wp.pos.copy()
            target[:2] = wp.pos[:2] - offset[:2]
            if wp.name in ("align", "lower", "release"):
                target[2] = wp.pos[2] - offset[2]
            return target
        return wp.pos


EXPERTS: dict[str, type[ScriptedExpert]] = {
    "Lift": LiftExpert,
    "PickPlaceCan": CanExpert,
    "NutAssemblySquare": SquareExpert,
}


def expert_for(env_name: str, perturbation: Perturbation | None = None, seed: int | None = None) -> ScriptedExpert:
    cls = EXPERTS.get(env_name)
    if cls is None:
        raise SimError(
            f"no scripted expert for env {env_name}: experts exist for {', '.join(EXPERTS)}"
        )
    return cls(perturbation=perturbation, seed=seed)
