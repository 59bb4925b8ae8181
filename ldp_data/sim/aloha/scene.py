"""The bimanual ViperX (ALOHA sim) scenes, loaded from the ``gym-aloha`` package's assets.

Two MJCF scenes ship with ``gym-aloha`` (``gym_aloha/assets``):

* the **end-effector scene** (``bimanual_viperx_end_effector_transfer_cube.xml``): the arms have
  no actuators; two mocap bodies are welded to the gripper links, and four position actuators
  drive the fingers;
* the **joint scene** (``bimanual_viperx_transfer_cube.xml``): sixteen position actuators, one per
  arm joint and finger.

The package is located with :func:`importlib.util.find_spec` and never imported (importing it
pulls in gymnasium and registers environments), and its files are only read, never modified.

Cameras defined by the assets: ``top``, ``angle``, ``front_close``, ``left_pillar``,
``right_pillar`` (world-fixed, fovy 78) and ``left_wrist`` / ``right_wrist`` (attached to each
arm's ``gripper_link``, fovy 20, looking at the point between the fingers). The wrist cameras
exist in the shipped XML, so no camera is added.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np

from ldp_data.errors import MissingDependencyError, SimError

DT = 0.02  # control period (s): 50 Hz
RATE_HZ = 50.0

# 8 values per arm: 6 arm joints, then the two finger slides (the right finger mirrors the left).
START_ARM_POSE = np.array([0.0, -0.96, 1.16, 0.0, -0.3, 0.0, 0.02239, -0.02239] * 2)

# Finger slide positions of the puppet gripper (m); normalised gripper 0 = closed, 1 = open.
GRIPPER_OPEN = 0.05800
GRIPPER_CLOSE = 0.01844

# Mocap poses that coincide with the gripper links at START_ARM_POSE (EE scene).
MOCAP_START_LEFT = np.array([-0.31718881, 0.5, 0.29525084, 1.0, 0.0, 0.0, 0.0])
MOCAP_START_RIGHT = np.array([0.31718881, 0.49999888, 0.29525084, 1.0, 0.0, 0.0, 0.0])

ARM_JOINTS = ["waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate"]
JOINT_NAMES = (
    [f"left_{j}" for j in ARM_JOINTS] + ["left_gripper"] + [f"right_{j}" for j in ARM_JOINTS] + ["right_gripper"]
)
"""The 14 entries of ``qpos``, ``qvel`` and ``action`` in ACT's order."""

CAMERAS = ("top", "angle", "front_close", "left_pillar", "right_pillar", "left_wrist", "right_wrist")

WELD_SOLIMP = (0.95, 0.99, 0.001)  # replaces the EE scene's (0.25, 0.25, 0.001)

EE_SCENE = "bimanual_viperx_end_effector_transfer_cube.xml"
JOINT_SCENE = "bimanual_viperx_transfer_cube.xml"

BOX_GEOM = "red_box"
TABLE_GEOM = "table"
LEFT_FINGER_GEOM = "vx300s_left/10_left_gripper_finger"
RIGHT_FINGER_GEOM = "vx300s_right/10_right_gripper_finger"


def normalize_gripper(x: np.ndarray | float) -> np.ndarray | float:
    """Finger slide position (m) -> normalised gripper opening (0 closed, 1 open)."""
    return (x - GRIPPER_CLOSE) / (GRIPPER_OPEN - GRIPPER_CLOSE)


def unnormalize_gripper(g: np.ndarray | float) -> np.ndarray | float:
    """Normalised gripper opening -> finger slide position (m)."""
    return g * (GRIPPER_OPEN - GRIPPER_CLOSE) + GRIPPER_CLOSE


def assets_dir() -> Path:
    """The installed ``gym_aloha/assets`` directory (the package is not imported)."""
    spec = importlib.util.find_spec("gym_aloha")
    if spec is None or spec.origin is None:
        raise MissingDependencyError(
            "'gym_aloha' (its MuJoCo assets) is required for ALOHA simulation: pip install 'ldp-data[aloha]'"
        )
    path = Path(spec.origin).parent / "assets"
    if not (path / JOINT_SCENE).is_file():
        raise SimError(f"{path}: gym-aloha assets not found (expected {JOINT_SCENE})")
    return path


def _mujoco():
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco
    except ImportError:
        raise MissingDependencyError(
            "'mujoco' is required for ALOHA simulation: pip install 'ldp-data[aloha]'"
        ) from None
    return mujoco


class AlohaScene:
    """One loaded scene (model + data) with helpers for the 14-d state, reward and cameras."""

    def __init__(self, xml_name: str) -> None:
        mujoco = _mujoco()
        self._mj = mujoco
        path = assets_dir() / xml_name
        try:
            self.model = mujoco.MjModel.from_xml_path(str(path))
        except Exception as exc:  # mujoco raises ValueError with a multi-line message
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise SimError(f"{path}: cannot load MuJoCo model: {first}") from None
        # The EE scene welds each mocap body to a gripper link with a very soft impedance
        # (solimp 0.25 0.25). Under MuJoCo 3.x the welded grippers then lag their mocap
        # orientation by 30-45 degrees against the joints' friction and the scripted policy
        # reaches the handover in 1 of 10 seeds (10/10 once stiffened; measured with MuJoCo
        # 3.3.7), so the welds are stiffened here, in memory only.
        for i in range(self.model.neq):
            if self.model.eq_type[i] == mujoco.mjtEq.mjEQ_WELD:
                self.model.eq_solimp[i, :3] = WELD_SOLIMP
        self._asset_shadowsize = int(self.model.vis.quality.shadowsize)
        self.data = mujoco.MjData(self.model)
        mujoco.mj_forward(self.model, self.data)  # positions valid before any reset
        self.n_substeps = max(1, int(round(DT / self.model.opt.timestep)))
        self.xml_name = xml_name

        def gid(name: str) -> int:
            i = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, name)
            if i < 0:
                raise SimError(f"{path}: geom '{name}' not found")
            return i

        self._box = gid(BOX_GEOM)
        self._table = gid(TABLE_GEOM)
        self._left_finger = gid(LEFT_FINGER_GEOM)
        self._right_finger = gid(RIGHT_FINGER_GEOM)
        jid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, "red_box_joint")
        if jid < 0:
            raise SimError(f"{path}: joint 'red_box_joint' not found")
        self._box_qadr = int(self.model.jnt_qposadr[jid])
        self._renderers: dict[tuple[int, int], object] = {}

    # -- state ------------------------------------------------------------------------------
    def reset(self, box_pose: np.ndarray) -> None:
        """Arms to START_ARM_POSE, cube to ``box_pose`` (xyz + quat wxyz), zero velocities."""
        mj = self._mj
        mj.mj_resetData(self.model, self.data)
        self.data.qpos[:16] = START_ARM_POSE
        self.data.qpos[self._box_qadr : self._box_qadr + 7] = box_pose
        if self.model.nmocap == 2:
            self.data.mocap_pos[0] = MOCAP_START_LEFT[:3]
            self.data.mocap_quat[0] = MOCAP_START_LEFT[3:]
            self.data.mocap_pos[1] = MOCAP_START_RIGHT[:3]
            self.data.mocap_quat[1] = MOCAP_START_RIGHT[3:]
            closed = unnormalize_gripper(0.0)
            self.data.ctrl[:] = [closed, -closed, closed, -closed]
        else:
            self.data.ctrl[:] = START_ARM_POSE
        mj.mj_forward(self.model, self.data)

    def step(self) -> None:
        """Advance one control period (DT) with the current ctrl / mocap targets."""
        self._mj.mj_step(self.model, self.data, nstep=self.n_substeps)

    def qpos14(self) -> np.ndarray:
        q = self.data.qpos
        return np.concatenate([q[0:6], [normalize_gripper(q[6])], q[8:14], [normalize_gripper(q[14])]])

    def qvel14(self) -> np.ndarray:
        v = self.data.qvel
        span = GRIPPER_OPEN - GRIPPER_CLOSE
        return np.concatenate([v[0:6], [v[6] / span], v[8:14], [v[14] / span]])

    def box_pose(self) -> np.ndarray:
        return self.data.qpos[self._box_qadr : self._box_qadr + 7].copy()

    def set_joint_command(self, action14: np.ndarray) -> None:
        """Joint scene: 14-d command (grippers normalised) -> 16 position targets."""
        gl = unnormalize_gripper(action14[6])
        gr = unnormalize_gripper(action14[13])
        self.data.ctrl[:] = np.concatenate([action14[0:6], [gl, -gl], action14[7:13], [gr, -gr]])

    def set_ee_command(self, left: np.ndarray, right: np.ndarray) -> None:
        """EE scene: per arm ``[xyz, quat wxyz, gripper]`` (8 values) -> mocap + finger ctrl."""
        self.data.mocap_pos[0] = left[:3]
        self.data.mocap_quat[0] = left[3:7]
        self.data.mocap_pos[1] = right[:3]
        self.data.mocap_quat[1] = right[3:7]
        gl = unnormalize_gripper(left[7])
        gr = unnormalize_gripper(right[7])
        self.data.ctrl[:] = [gl, -gl, gr, -gr]

    def commanded_grippers(self) -> tuple[float, float]:
        """EE scene: the normalised finger commands currently in ctrl (left, right)."""
        return float(normalize_gripper(self.data.ctrl[0])), float(normalize_gripper(self.data.ctrl[2]))

    # -- task -------------------------------------------------------------------------------
    def reward(self) -> int:
        """Transfer-cube reward level 0-4 from the current contacts (pairs are unordered).

        1: the right arm's finger touches the cube; 2: ... and the cube is off the table;
        3: the left arm's finger touches the cube; 4: ... and the cube is off the table.
        """
        n = self.data.ncon
        if n == 0:
            return 0
        g = np.asarray(self.data.contact.geom[:n])
        with_box = np.where(g[:, 0] == self._box, g[:, 1], np.where(g[:, 1] == self._box, g[:, 0], -1))
        touching = set(int(x) for x in with_box if x >= 0)
        right = self._right_finger in touching
        left = self._left_finger in touching
        on_table = self._table in touching
        if left and not on_table:
            return 4
        if left:
            return 3
        if right and not on_table:
            return 2
        if right:
            return 1
        return 0

    # -- cameras ----------------------------------------------------------------------------
    def render(self, camera: str, height: int, width: int) -> np.ndarray:
        """One RGB frame (H, W, 3) uint8, upright, rendered at the requested size."""
        key = (height, width)
        r = self._renderers.get(key)
        if r is None:
            vis = self.model.vis.global_
            if width > vis.offwidth or height > vis.offheight:
                vis.offwidth = max(width, vis.offwidth)
                vis.offheight = max(height, vis.offheight)
            # The assets ask for a 4096² shadow map, which costs more than the frame itself at
            # small sizes on a software renderer: use 1024² up to 256 px (read at context
            # creation, so each renderer keeps the size it was made with).
            self.model.vis.quality.shadowsize = 1024 if max(height, width) <= 256 else self._asset_shadowsize
            try:
                r = self._mj.Renderer(self.model, height=height, width=width)
            except Exception as exc:
                raise SimError(
                    f"cannot create a {height}x{width} offscreen renderer ({exc}); set MUJOCO_GL=egl or osmesa"
                ) from None
            self._renderers[key] = r
        try:
            r.update_scene(self.data, camera=camera)
        except Exception:
            raise SimError(
                f"{self.xml_name}: camera '{camera}' not found; available: {', '.join(self.camera_names())}"
            ) from None
        return r.render().copy()

    def camera_names(self) -> list[str]:
        mj = self._mj
        return [mj.mj_id2name(self.model, mj.mjtObj.mjOBJ_CAMERA, i) for i in range(self.model.ncam)]

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()
