"""The simulated Franka Panda: its model and constants, kinematics in a client of its own (IK,
FK), and joint position control along IK waypoints with every reach checked."""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

import numpy as np
import pybullet as pb
import pybullet_data
from scipy.spatial.transform import Rotation, Slerp

from factory.errors import FactoryError
from factory.geometry.transforms import make_transform, matrix_to_pose, pose_to_matrix

PANDA_URDF = "franka_panda/panda.urdf"


ARM_JOINTS = tuple(range(7))


ARM_FORCES_N = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)


FINGER_JOINTS = (9, 10)


FINGER_FORCE_N = 20.0


FINGER_MAX_M = 0.04  # per finger: the gap between the pads is twice the joint value


HAND_LINK = 8


HOME_Q = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)


# The grasp point between the finger pads, and the pads' tips, on the hand's approach axis (z).
T_HAND_GRASP = make_transform(np.eye(3), np.array([0.0, 0.0, 0.105]))


FINGERTIP_M = 0.112


# A wrist camera (OpenCV axes) in front of the hand, looking along the approach axis; image up
# points along the hand's +x, which faces away from the base when the hand points down.
T_HAND_CAM = make_transform(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.array([0.07, 0.0, 0.02]))


WAYPOINT_M = 0.01


WAYPOINT_RAD = 0.05


STEPS_PER_WAYPOINT = 4


CONVERGE_STEPS = 240


REACH_TOL_M = 0.01


REACH_TOL_RAD = 0.05


class ReconfigureError(FactoryError):
    """The arm cannot rearrange this scene: nothing graspable, no free slot, a target missed."""


class Kinematics:
    """A kinematics-only Panda in its own client: IK that may reset joints freely, and FK."""

    def __init__(self, client: int, T_world_base: np.ndarray) -> None:
        self.client = client
        self.body = load_panda(client, T_world_base)
        info = [pb.getJointInfo(self.body, j, physicsClientId=client) for j in range(pb.getNumJoints(self.body, physicsClientId=client))]
        movable = [i for i in info if i[2] != pb.JOINT_FIXED]
        self.lower = [float(i[8]) for i in movable]
        self.upper = [float(i[9]) for i in movable]
        self.ranges = [u - lo for lo, u in zip(self.lower, self.upper)]

    def _set(self, q: Sequence[float]) -> None:
        for j, v in zip(ARM_JOINTS, q):
            pb.resetJointState(self.body, j, float(v), physicsClientId=self.client)

    def fk(self, q: Sequence[float]) -> np.ndarray:
        """T_world_hand at joint configuration q."""
        self._set(q)
        return link_pose(self.body, HAND_LINK, self.client)

    def ik(self, T_world_hand: np.ndarray, seed: Sequence[float], rounds: int = 20) -> tuple[tuple[float, ...], float, float]:
        """Joint configuration for a hand pose, and its position (m) and rotation (rad) errors."""
        pos, quat = matrix_to_pose(T_world_hand)
        q = tuple(float(v) for v in seed)
        err = rot = np.inf
        for _ in range(rounds):
            self._set(q)
            sol = pb.calculateInverseKinematics(
                self.body, HAND_LINK, pos.tolist(), quat.tolist(), lowerLimits=self.lower, upperLimits=self.upper,
                jointRanges=self.ranges, restPoses=list(q) + [FINGER_MAX_M, FINGER_MAX_M],
                maxNumIterations=100, residualThreshold=1e-6, physicsClientId=self.client,
            )
            q = tuple(float(np.clip(v, lo, hi)) for v, lo, hi in zip(sol[:7], self.lower, self.upper))
            T = self.fk(q)
            err = float(np.linalg.norm(T[:3, 3] - pos))
            rot = angle_rad(T, T_world_hand)
            if err < 1e-4 and rot < 1e-3:
                break
        return q, err, rot


@contextmanager
def open_kinematics(T_world_base: np.ndarray) -> Iterator[Kinematics]:
    client = pb.connect(pb.DIRECT)
    try:
        yield Kinematics(client, T_world_base)
    finally:
        pb.disconnect(physicsClientId=client)


def load_panda(client: int, T_world_base: np.ndarray) -> int:
    pos, quat = matrix_to_pose(T_world_base)
    body = pb.loadURDF(os.path.join(pybullet_data.getDataPath(), PANDA_URDF), pos.tolist(), quat.tolist(),
                       useFixedBase=True, physicsClientId=client)
    for j, v in zip(ARM_JOINTS, HOME_Q):
        pb.resetJointState(body, j, v, physicsClientId=client)
    for j in FINGER_JOINTS:
        pb.resetJointState(body, j, FINGER_MAX_M, physicsClientId=client)
    return body


def angle_rad(T_a: np.ndarray, T_b: np.ndarray) -> float:
    return float(np.linalg.norm(Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).as_rotvec()))


def link_pose(body: int, link: int, client: int) -> np.ndarray:
    s = pb.getLinkState(body, link, computeForwardKinematics=True, physicsClientId=client)
    return pose_to_matrix(np.array(s[4]), np.array(s[5]))


class Arm:
    """The simulated Panda: joint position control along IK waypoints; every reach is checked."""

    def __init__(self, client: int, kin: Kinematics, T_world_base: np.ndarray, what: str) -> None:
        self.client, self.kin, self.what = client, kin, what
        self.body = load_panda(client, T_world_base)
        self.q: tuple[float, ...] = HOME_Q
        self.fingers_m = FINGER_MAX_M
        self.target = link_pose(self.body, HAND_LINK, client)
        self.errors: list[float] = []
        self.steps = 0
        self._command()

    def _command(self) -> None:
        pb.setJointMotorControlArray(self.body, ARM_JOINTS, pb.POSITION_CONTROL, targetPositions=list(self.q),
                                     forces=list(ARM_FORCES_N), physicsClientId=self.client)
        pb.setJointMotorControlArray(self.body, FINGER_JOINTS, pb.POSITION_CONTROL, targetPositions=[self.fingers_m] * 2,
                                     forces=[FINGER_FORCE_N] * 2, physicsClientId=self.client)

    def step(self, n: int) -> None:
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)
        self.steps += n

    def joint_positions(self, joints: Sequence[int]) -> np.ndarray:
        return np.array([s[0] for s in pb.getJointStates(self.body, joints, physicsClientId=self.client)])

    def move(self, T_world_hand: np.ndarray, phase: str) -> None:
        """Straight line (position) and slerp (orientation) from the last target to this one."""
        T0 = self.target
        d = float(np.linalg.norm(T_world_hand[:3, 3] - T0[:3, 3]))
        rots = Rotation.from_matrix(np.stack([T0[:3, :3], T_world_hand[:3, :3]]))
        angle = float(np.linalg.norm((rots[0].inv() * rots[1]).as_rotvec()))
        n = max(1, int(np.ceil(max(d / WAYPOINT_M, angle / WAYPOINT_RAD))))
        slerp = Slerp([0.0, 1.0], rots)
        for i in range(1, n + 1):
            t = i / n
            T = make_transform(slerp(t).as_matrix(), (1 - t) * T0[:3, 3] + t * T_world_hand[:3, 3])
            self.q, _, _ = self.kin.ik(T, self.q)
            self._command()
            self.step(STEPS_PER_WAYPOINT)
        for _ in range(CONVERGE_STEPS // 12):
            if np.abs(self.joint_positions(ARM_JOINTS) - self.q).max() < 1e-3:
                break
            self.step(12)
        self.target = T_world_hand
        T = link_pose(self.body, HAND_LINK, self.client)
        err, rot = float(np.linalg.norm(T[:3, 3] - T_world_hand[:3, 3])), angle_rad(T, T_world_hand)
        self.errors.append(err)
        if err > REACH_TOL_M or rot > REACH_TOL_RAD:
            raise ReconfigureError(f"{self.what}: {phase}: the hand stopped {err * 1000:.1f} mm and {np.degrees(rot):.1f} deg from its "
                                   f"target at {np.round(T_world_hand[:3, 3], 3).tolist()} (tolerance {REACH_TOL_M * 1000:.0f} mm, "
                                   f"{np.degrees(REACH_TOL_RAD):.0f} deg)")

    def grip(self, fingers_m: float) -> None:
        self.fingers_m = fingers_m
        self._command()
        self.step(24)
        for _ in range(CONVERGE_STEPS // 12):
            before = self.joint_positions(FINGER_JOINTS)
            self.step(12)
            if np.abs(self.joint_positions(FINGER_JOINTS) - before).max() < 1e-4:
                break

    def touches(self, body: int) -> bool:
        return any(pb.getContactPoints(self.body, body, linkIndexA=f, physicsClientId=self.client) for f in FINGER_JOINTS)
