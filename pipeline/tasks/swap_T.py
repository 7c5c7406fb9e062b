"""swap_T (M(1)), after RMBench's swap_T, the paper's ablation task (Table IV) beside swap_blocks: a red and a blue
T-block stand on the bare table, each at its own heading; the robot swaps their poses, position *and*
orientation, through a free mat: red onto the free mat, blue to red's start pose, then red to blue's start pose.

What must be remembered: red's start heading. Once red is on the free mat (at a yaw drawn independently of its
start), nothing in the scene shows how it stood: its start spot is bare table. When the arm then carries blue to
red's spot, it must put it down at red's start heading, one of four (-60°, -20°, 20°, 60°, ± 6° of jitter; the
check allows 15°, as RMBench), so a policy without memory picks the right one with chance 1/4. The choice is the
heading (nearest of the four) at which blue is first put down in red's place. Blue's start heading must be
remembered too, for the last move; the expert also waits that evidence out of the window before carrying red to
blue's spot, but the memory variable and its chance are red's heading, the first decision.

Evidence interval: from the start until red rests on the free mat (the arm has turned it to the mat's yaw before
it goes down). The expert then picks blue and holds it lifted until the evidence has left the local window
(`min_gap_steps`), marks the decision, and carries it to red's spot.

Where ours differs from RMBench's (docs/design.md, "Tasks"):
- one Panda instead of two arms: RMBench lifts both T-blocks at once and puts each down in the other's pose;
  ours needs a free mat to park red on, and its stages follow the order the instruction states (red first);
- the T is two boxes welded in one body (a 10 x 2.5 cm bar and a 7 x 2.5 cm stem, 4 cm tall), grasped across
  the stem next to the bar, near the centre of mass (RMBench's is a mesh model);
- four discrete start headings instead of a continuous ±43° (a discrete memory variable, so that a choice and
  a chance level exist); the spots are fixed up to ±1 cm of jitter, so the position needs no memory;
- the verdict as RMBench's (each block within 2.5 cm and 15° of the other's start pose, released, on the
  table), and in addition every stage in the instruction's order.
"""
from __future__ import annotations

import numpy as np

from pipeline.tasks import expert as ex
from pipeline.tasks.base import MemoryTaskEnv, Outcome, TABLE_TOP_Z

SPOTS = {"red": (0.02, -0.14), "blue": (0.02, 0.14)}  # start spots on the bare table (RMBench: no marks)
FREE_MAT = (-0.14, 0.0)
HEADINGS = (-1.047, -0.349, 0.349, 1.047)  # rad: -60°, -20°, 20°, 60°; 40° apart, > 2 x the 15° tolerance
HEADING_JITTER = 0.1  # rad (±6°), so that no start heading is exactly one of the four
JITTER = 0.01  # m, position noise of a start spot (modest, as the other tasks)
HALF = 0.02  # half height of a T (m)
# the T in its body frame: the origin is the grasp point on the stem (x along the stem, the fingers close along
# y); the bar at the +x end. Centre of mass at x ≈ +0.013: the grasp is 1.3 cm from it, 1 cm clear of the bar.
T_PARTS = (((0.0325, 0.0, 0.0), (0.0125, 0.05, HALF)),  # bar: 2.5 x 10 cm
           ((-0.015, 0.0, 0.0), (0.035, 0.0125, HALF)))  # stem: 7 x 2.5 cm, from x = -0.05 to the bar
POS_TOL = 0.025  # m, as RMBench's check
ANGLE_TOL = np.deg2rad(15.0)  # as RMBench's check (the full rotation: a tipped T fails too)
CHOICE_RADIUS = 0.05  # m: blue put down this close to red's spot counts as the robot's choice of heading
RED, BLUE = (0.85, 0.15, 0.1, 1), (0.15, 0.3, 0.85, 1)


def _yaw(quat_xyzw) -> float:
    """Full yaw about z (a T has no rotational symmetry)."""
    x, y, z, w = quat_xyzw
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _angle_to_yaw(quat_xyzw, yaw) -> float:
    """Rotation angle (rad) between a body orientation and the upright orientation at `yaw`."""
    target = np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])
    return float(2 * np.arccos(np.clip(abs(np.dot(quat_xyzw, target)), 0.0, 1.0)))


def nearest_heading(yaw: float) -> int:
    wrapped = [abs((yaw - h + np.pi) % (2 * np.pi) - np.pi) for h in HEADINGS]
    return int(np.argmin(wrapped))


class SwapT(MemoryTaskEnv):
    name = "swap_T"
    instruction = ("Swap the poses of the red and blue T-blocks, position and orientation: red onto the free mat, "
                   "blue to where red was, then red to where blue was.")
    tmc = "M(1)"
    horizon_steps = 800  # the expert takes ~500 steps, ~740 at --frame-stride 8 (its holds double)
    stage_names = ("red_to_free_mat", "blue_to_red_pose", "red_to_blue_pose")
    memory_variable = "red_heading"
    n_choices = len(HEADINGS)

    def build_scene(self):
        self.add_fixture("free_mat", FREE_MAT, (0.06, 0.06, 0.002), (0.45, 0.5, 0.6, 1))
        self.add_block("red", HALF, RED, parts=T_PARTS)
        self.add_block("blue", HALF, BLUE, parts=T_PARTS)

    def sample_variant(self, rng):
        red, blue = (int(k) for k in rng.integers(len(HEADINGS), size=2))
        jitter = rng.uniform(-JITTER, JITTER, (3, 2))
        yaw_jitter = rng.uniform(-HEADING_JITTER, HEADING_JITTER, 2)
        start = {"red": (np.array(SPOTS["red"]) + jitter[0]).tolist(),
                 "blue": (np.array(SPOTS["blue"]) + jitter[1]).tolist()}
        return {"red_heading": red, "blue_heading": blue, "start_xy": start,
                "start_yaw": {"red": HEADINGS[red] + float(yaw_jitter[0]), "blue": HEADINGS[blue] + float(yaw_jitter[1])},
                # where on the free mat red is parked, at a yaw independent of its start heading
                "park_xy": (np.array(FREE_MAT) + jitter[2]).tolist(), "park_yaw": float(rng.uniform(-0.2, 0.2))}

    def place_variant(self):
        v = self.variant
        for block in ("red", "blue"):
            self.set_block_pose(block, v["start_xy"][block], v["start_yaw"][block])
        self.placed_heading = None  # the heading blue was first put down at in red's place (the choice)

    def resting(self, block) -> bool:
        return bool(self.body_pos(block)[2] < TABLE_TOP_Z + 1.6 * HALF) and not self.block_grasped(block)

    def at_start_pose_of(self, block, owner) -> bool:
        """Whether `block` rests, released, within the tolerances of `owner`'s start pose."""
        v = self.variant
        near = np.linalg.norm(self.body_pos(block)[:2] - v["start_xy"][owner]) < POS_TOL
        turned = _angle_to_yaw(self.body_quat_xyzw(block), v["start_yaw"][owner]) < ANGLE_TOL
        return bool(near and turned) and self.resting(block)

    def update_stage(self):
        v = self.variant
        red_parked = self.block_on("red", "free_mat")
        if (self.placed_heading is None and self.resting("blue")
                and np.linalg.norm(self.body_pos("blue")[:2] - v["start_xy"]["red"]) < CHOICE_RADIUS):
            self.placed_heading = nearest_heading(_yaw(self.body_quat_xyzw("blue")))
        # each stage counts only while the ones before it still hold, in the instruction's order (issue 28): blue
        # goes to red's place while red is on the free mat, red to blue's while blue stays in red's place
        if self.stage == 0 and red_parked and self.at_start_pose_of("blue", "blue"):
            self.advance_stage()
        elif self.stage == 1 and red_parked and self.at_start_pose_of("blue", "red"):
            self.advance_stage()
        elif self.stage == 2 and self.at_start_pose_of("blue", "red") and self.at_start_pose_of("red", "blue"):
            self.advance_stage()

    def outcome(self):
        swapped = self.at_start_pose_of("blue", "red") and self.at_start_pose_of("red", "blue")
        return Outcome(success=self.stage == 3 and swapped, stages_done=self.stage, n_stages=3,
                       choice=self.placed_heading)

    def evidence_end(self):
        return self.stage_steps[0] if self.stage_steps else None

    def _pick(self, c, block):
        pos = self.body_pos(block)
        yield from ex.pick(c, pos[:2], HALF, _yaw(self.body_quat_xyzw(block)))

    def _wait_out(self, c, since: int):
        """Hold still until the evidence that ended at step `since` has left the local window."""
        yield from ex.hold(c, max(0, self.min_gap_steps() - (self.step_count - since)))

    def expert(self):
        v = self.variant
        c = ex.Cursor(self)
        yield from self._pick(c, "red")
        yield from ex.place(c, v["park_xy"], HALF, surface=0.004, yaw=v["park_yaw"])
        yield from self._pick(c, "blue")
        # The decision (at which heading blue goes down in red's place) must come after red's start heading has
        # left the local window (docs/design.md, "Tasks"): hold blue lifted above its spot until it has.
        yield from self._wait_out(c, self.stage_steps[0])
        self.events.append((self.step_count, "decision"))
        yield from ex.place(c, v["start_xy"]["red"], HALF, yaw=v["start_yaw"]["red"])
        yield from self._pick(c, "red")
        # blue's start heading, in view until blue was turned to red's on the way, leaves the window too
        yield from self._wait_out(c, self.stage_steps[1])
        self.events.append((self.step_count, "recall_blue_heading"))
        yield from ex.place(c, v["start_xy"]["blue"], HALF, yaw=v["start_yaw"]["blue"])
        yield from ex.home(c, self)
