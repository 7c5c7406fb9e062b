"""rearrange_blocks (M(1)), after RMBench: three places in a row — a mat at each end and a plain spot in the
middle. Two identical blocks: one in the middle, the other on one of the two mats. The robot moves the middle
block to the empty mat, presses the button, then moves the block that was on a mat from the start into the
middle.

What must be remembered: which mat held a block from the start. After the first move both mats hold a block and
the two blocks look the same, so after the press nothing in view tells which one to bring back (chance 1/2
without memory). The choice is the mat the robot takes a block from into the middle.

Evidence interval: from the start until the arm arrives over the button. The empty mat is in view until the
middle block lands on it, and the arm's way from that mat to the button still shows which mat was just filled.
The robot puts the block down at a pose drawn like the start poses (±1 cm, ±0.2 rad), so that its pose does
not give away which block it moved.
"""
from __future__ import annotations

import numpy as np

from pipeline.tasks import expert as ex
from pipeline.tasks.base import MemoryTaskEnv, Outcome

MATS = ((0.06, -0.15), (0.06, 0.15))
MIDDLE = (0.06, 0.0)
BUTTON = (-0.15, 0.0)
JITTER = 0.01  # m, block position noise (modest, as RMBench)
HALF = 0.02  # block half-size (m)
BLOCK_RGBA = (0.9, 0.6, 0.1, 1)  # both blocks alike: only memory tells them apart after the first move


class RearrangeBlocks(MemoryTaskEnv):
    name = "rearrange_blocks"
    instruction = ("Move the middle block to the empty mat, press the button, then move the block that was on a "
                   "mat from the start to the middle.")
    tmc = "M(1)"
    horizon_steps = 700
    stage_names = ("to_empty_mat", "press_button", "to_middle")
    memory_variable = "first_mat"
    n_choices = len(MATS)

    def build_scene(self):
        for i, xy in enumerate(MATS):
            self.add_fixture(f"mat{i}", xy, (0.04, 0.04, 0.002), (0.45, 0.5, 0.6, 1))
        self.add_fixture("middle", MIDDLE, (0.04, 0.04, 0.002), (0.85, 0.85, 0.8, 1))
        self.add_fixture("button", BUTTON, (0.025, 0.025, 0.012), (0.8, 0.1, 0.1, 1))
        # "first" starts on a mat, "moved" in the middle; the names are privileged, the colours identical
        self.add_block("first", HALF, BLOCK_RGBA)
        self.add_block("moved", HALF, BLOCK_RGBA)

    def sample_variant(self, rng):
        return {"first_mat": int(rng.integers(len(MATS))), "jitter": rng.uniform(-JITTER, JITTER, 4).tolist(),
                "yaw": rng.uniform(-0.2, 0.2, 2).tolist(),
                # where on its target each move puts the block: drawn like the start poses, so that the block
                # placed on the empty mat cannot be told from the one that started on a mat by its pose
                "place_jitter": rng.uniform(-JITTER, JITTER, (2, 2)).tolist(),
                "place_yaw": rng.uniform(-0.2, 0.2, 2).tolist()}

    def place_variant(self):
        v = self.variant
        self.set_block_pose("first", np.array(MATS[v["first_mat"]]) + v["jitter"][:2], v["yaw"][0])
        self.set_block_pose("moved", np.array(MIDDLE) + v["jitter"][2:], v["yaw"][1])
        self.over_button = None  # the step the arm arrived over the button after the first move (evidence end)

    @property
    def empty_mat(self) -> int:
        return 1 - self.variant["first_mat"]

    def update_stage(self):
        v = self.variant
        if self.stage == 0 and self.block_on("moved", f"mat{self.empty_mat}") and self.block_on("first", f"mat{v['first_mat']}"):
            self.advance_stage()
        elif self.stage == 1:
            centre, radius = self.button_zone("button")
            if self.over_button is None and np.linalg.norm(self.eef_pos()[:2] - centre[:2]) < radius:
                self.over_button = self.step_count
            # the instruction's order (issue 28): the press counts while the block that started on a mat is still
            # over it, so it goes to the middle after the press (a press before the first move is no use either)
            if self.pressed_now("button") and self.block_over("first", f"mat{v['first_mat']}"):
                self.advance_stage()
        elif (self.stage == 2 and self.block_on("first", "middle") and self.block_on("moved", f"mat{self.empty_mat}")
              and not self.gripper_closed()):
            self.advance_stage()


    def outcome(self):
        v = self.variant
        choice = None
        if self.stage >= 2:
            if self.block_on("first", "middle"):
                choice = v["first_mat"]
            elif self.block_on("moved", "middle"):
                choice = self.empty_mat
        success = (self.stage == 3 and len(self.presses()) == 1 and not self.gripper_closed()
                   and self.block_on("first", "middle") and self.block_on("moved", f"mat{self.empty_mat}"))
        return Outcome(success=success, stages_done=self.stage, n_stages=3, choice=choice,
                       extra={"presses": len(self.presses())})

    def evidence_end(self):
        if self.over_button is not None:
            return self.over_button
        return self.stage_steps[0] if self.stage_steps else None

    def expert(self):
        v = self.variant
        c = ex.Cursor(self)
        yield from ex.pick(c, self.body_pos("moved")[:2], HALF, ex.block_yaw(self.body_quat_xyzw("moved")))
        yield from ex.place(c, np.array(MATS[self.empty_mat]) + v["place_jitter"][0], HALF, surface=0.004,
                            yaw=v["place_yaw"][0])
        top, _ = self.button_zone("button")
        yield from ex.press(c, top)
        yield from ex.gripper(c, ex.GRIPPER_OPEN)
        # The decision (which mat) must come after the evidence has left the local window
        # (docs/design.md, "Tasks"): hover above the button until it has.
        yield from ex.hold(c, max(0, self.min_gap_steps() - (self.step_count - self.over_button)))
        self.events.append((self.step_count, "decision"))
        first = self.body_pos("first")
        yield from ex.pick(c, first[:2], HALF, ex.block_yaw(self.body_quat_xyzw("first")))
        yield from ex.place(c, np.array(MIDDLE) + v["place_jitter"][1], HALF, surface=0.004, yaw=v["place_yaw"][1])
        yield from ex.home(c, self)
