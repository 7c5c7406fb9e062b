"""Scripted experts: Cartesian motion primitives turned into absolute joint targets by differential IK.

A task's `expert()` is a generator that yields one `(eef target xyz, yaw, gripper)` per control step, built from
the primitives below (move, hold, pick, place, press). `JointExpert` converts each target into the paper's
action (7 absolute joint angles + gripper) by damped least-squares IK on a private kinematic copy of the
robot, so the commanded trajectory is smooth and independent of the controller's tracking lag; the
JOINT_POSITION controller then tracks it. Because the simulator is deterministic, replaying the recorded
actions from the same seed reproduces the episode exactly (docs/design.md, "Tasks").
"""
from __future__ import annotations

import mujoco
import numpy as np

from pipeline.tasks.base import GRIPPER_CLOSED, GRIPPER_OPEN, TABLE_TOP_Z

SPEED = 0.30  # m/s of the eef target: 1.5 cm per 20 Hz step, tracked with < 1 cm lag at kp 150
SLOW = 0.12  # m/s near contact (descents, presses)
HOVER = 0.12  # m above the table top for transit
SETTLE = 6  # steps to wait at the bottom before closing / after opening the gripper
GRIP_STEPS = 10  # steps for the fingers to close or open


def _rotvec(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of a rotation matrix (3, 3)."""
    cos = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-7:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return axis * angle


def block_yaw(quat_xyzw) -> float:
    """Yaw of a cube about z, folded onto its 90° symmetry: the grasp yaw in [-pi/4, pi/4)."""
    x, y, z, w = quat_xyzw
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return float((yaw + np.pi / 4) % (np.pi / 2) - np.pi / 4)


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class JointExpert:
    """Turns a task's Cartesian expert into absolute joint actions, one per control step."""

    def __init__(self, env, iters: int = 3, damping: float = 1e-3, null_gain: float = 0.05):
        self.env = env
        self.model = env.sim.model._model
        self.kin = mujoco.MjData(self.model)
        self.kin.qpos[:] = env.sim.data.qpos
        robot = env.robots[0]
        self.qpos_idx = np.array(robot._ref_joint_pos_indexes)
        self.dof_idx = np.array(robot._ref_joint_vel_indexes)
        self.site = env.eef_site
        self.iters, self.damping, self.null_gain = iters, damping, null_gain
        self.q = np.array(env.sim.data.qpos[self.qpos_idx])
        self.q_home = self.q.copy()
        mujoco.mj_kinematics(self.model, self.kin)
        self.r_down = np.array(self.kin.site_xmat[self.site]).reshape(3, 3)  # initial orientation: pointing down
        self.plan = env.expert()

    def ik(self, pos: np.ndarray, yaw: float) -> np.ndarray:
        r_target = _rot_z(yaw) @ self.r_down
        jp, jr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        q = self.q.copy()
        for _ in range(self.iters):
            self.kin.qpos[self.qpos_idx] = q
            mujoco.mj_kinematics(self.model, self.kin)
            mujoco.mj_comPos(self.model, self.kin)
            err_p = pos - self.kin.site_xpos[self.site]
            err_r = _rotvec(r_target @ np.array(self.kin.site_xmat[self.site]).reshape(3, 3).T)
            mujoco.mj_jacSite(self.model, self.kin, jp, jr, self.site)
            jac = np.vstack([jp[:, self.dof_idx], jr[:, self.dof_idx]])  # (6, 7)
            err = np.concatenate([err_p, err_r])
            jjt = jac @ jac.T + self.damping * np.eye(6)
            pinv = jac.T @ np.linalg.solve(jjt, np.eye(6))
            dq = pinv @ err + (np.eye(7) - pinv @ jac) @ (self.null_gain * (self.q_home - q))
            q = q + dq
        return q

    def __iter__(self):
        return self

    def __next__(self) -> np.ndarray:
        pos, yaw, grip = next(self.plan)  # StopIteration ends the demonstration
        self.q = self.ik(np.asarray(pos, float), float(yaw))
        return np.concatenate([self.q, [grip]]).astype(np.float64)


# --- motion primitives: generators of (pos, yaw, gripper) ------------------------------------------------

class Cursor:
    """The expert's commanded eef pose and gripper, advanced by the primitives."""

    def __init__(self, env):
        self.pos = env.eef_pos().copy()
        self.yaw = 0.0
        self.grip = GRIPPER_OPEN


def move(c: Cursor, target, yaw=None, speed=SPEED):
    """Straight line to `target` at `speed`, turning to `yaw` on the way."""
    target = np.asarray(target, float)
    yaw0, yaw1 = c.yaw, c.yaw if yaw is None else yaw
    dist = np.linalg.norm(target - c.pos)
    n = max(1, int(np.ceil(dist / (speed / 20.0))), int(np.ceil(abs(yaw1 - yaw0) / 0.12)))
    start = c.pos.copy()
    for k in range(1, n + 1):
        a = k / n
        a = a * a * (3 - 2 * a)  # smoothstep: gentle start and stop
        c.pos, c.yaw = start + a * (target - start), yaw0 + a * (yaw1 - yaw0)
        yield c.pos.copy(), c.yaw, c.grip


def hold(c: Cursor, steps: int):
    for _ in range(steps):
        yield c.pos.copy(), c.yaw, c.grip


def gripper(c: Cursor, value: float):
    c.grip = value
    yield from hold(c, GRIP_STEPS)


def pick(c: Cursor, xy, half: float, yaw=0.0):
    """Approach above, descend, grasp, lift."""
    yield from move(c, [xy[0], xy[1], TABLE_TOP_Z + HOVER], yaw)
    yield from move(c, [xy[0], xy[1], TABLE_TOP_Z + half], speed=SLOW)
    yield from hold(c, SETTLE)
    yield from gripper(c, GRIPPER_CLOSED)
    yield from move(c, [xy[0], xy[1], TABLE_TOP_Z + HOVER], speed=SLOW)


def place(c: Cursor, xy, half: float, surface: float = 0.0, yaw=None):
    """Carry above, lower onto the surface (height above the table), release, retreat."""
    yield from move(c, [xy[0], xy[1], TABLE_TOP_Z + HOVER], yaw)
    yield from move(c, [xy[0], xy[1], TABLE_TOP_Z + surface + half + 0.004], speed=SLOW)
    yield from hold(c, SETTLE)
    yield from gripper(c, GRIPPER_OPEN)
    yield from move(c, [xy[0], xy[1], TABLE_TOP_Z + HOVER], speed=SLOW)


def press(c: Cursor, xyz_top, depth: float = 0.012):
    """Close the fingers, come down on a button cap, go back up. `xyz_top` is the cap's top centre."""
    x, y, z = xyz_top
    c.grip = GRIPPER_CLOSED
    yield from move(c, [x, y, z + 0.08])
    yield from move(c, [x, y, z + depth], speed=SLOW)
    yield from hold(c, 3)
    yield from move(c, [x, y, z + 0.08], speed=SLOW)


def home(c: Cursor, env):
    """Back to a neutral pose above the table's near edge."""
    yield from move(c, [-0.08, 0.0, TABLE_TOP_Z + 0.2], 0.0)
