"""put_back_block (M(1)), after RMBench: the block starts on one of four identical mats, is moved to the centre,
the button is pressed, and the block goes back to the mat it started on. After the press, every mat looks the
same: the robot must remember where the block came from (chance 1/4 without memory)."""
from __future__ import annotations

import numpy as np

from pipeline.tasks import expert as ex
from pipeline.tasks.base import MemoryTaskEnv, Outcome, TABLE_TOP_Z

MATS = ((-0.10, -0.16), (0.10, -0.16), (-0.10, 0.16), (0.10, 0.16))
CENTRE = (0.0, 0.0)
BUTTON = (-0.17, 0.0)
JITTER = 0.01  # m, block position noise on its mat: modest, as RMBench (issue 2)
HALF = 0.02  # block half-size (m)


class PutBackBlock(MemoryTaskEnv):
    name = "put_back_block"
    instruction = "Move the block to the centre, press the button, then put the block back where it was."
    tmc = "M(1)"
    horizon_steps = 700
    stage_names = ("to_centre", "press_button", "put_back")
    memory_variable = "start_mat"
    n_choices = len(MATS)

    def build_scene(self):
        for i, xy in enumerate(MATS):
            self.add_fixture(f"mat{i}", xy, (0.04, 0.04, 0.002), (0.45, 0.5, 0.6, 1), collide=True)
        self.add_fixture("centre", CENTRE, (0.04, 0.04, 0.002), (0.85, 0.85, 0.8, 1))
        self.add_fixture("button", BUTTON, (0.025, 0.025, 0.012), (0.8, 0.1, 0.1, 1))
        self.add_block("block", HALF, (0.9, 0.6, 0.1, 1))

    def sample_variant(self, rng):
        return {"start_mat": int(rng.integers(len(MATS))), "jitter": rng.uniform(-JITTER, JITTER, 2).tolist(),
                "yaw": float(rng.uniform(-0.2, 0.2))}

    def place_variant(self):
        v = self.variant
        self.set_block_pose("block", np.array(MATS[v["start_mat"]]) + v["jitter"], v["yaw"])

    def mat_under_block(self) -> int | None:
        for i in range(len(MATS)):
            if self.block_on("block", f"mat{i}"):
                return i
        return None

    def update_stage(self):
        if self.stage == 0 and self.block_on("block", "centre"):
            self.advance_stage()
        elif self.stage == 1 and self.pressed_now("button") and self.block_over("block", "centre"):
            # the order the instruction states: the press counts with the block at the centre (resting or held
            # above it), so the block must leave the centre after the press (a press after putting the block back
            # early, or before moving it, is no use; issue 28)
            self.advance_stage()
        elif self.stage == 2 and self.mat_under_block() == self.variant["start_mat"] and not self.block_grasped("block"):
            self.advance_stage()


    def outcome(self):
        choice = self.mat_under_block() if self.stage >= 2 else None
        return Outcome(success=self.stage == 3, stages_done=self.stage, n_stages=3, choice=choice)

    def evidence_end(self):
        return self.stage_steps[0] if self.stage_steps else None

    def expert(self):
        c = ex.Cursor(self)
        start = self.body_pos("block")
        yield from ex.pick(c, start[:2], HALF, self.variant["yaw"])
        yield from ex.place(c, CENTRE, HALF, surface=0.004)
        top, _ = self.button_zone("button")
        yield from ex.press(c, top)
        yield from ex.gripper(c, ex.GRIPPER_OPEN)
        block = self.body_pos("block")
        yield from ex.move(c, [block[0], block[1], TABLE_TOP_Z + ex.HOVER], 0.0)
        yield from ex.pick(c, block[:2], HALF, 0.0)
        # The decision (which mat) must come after the evidence has left the local window
        # (docs/design.md, "Tasks"): hold the block above the centre until it has, so that every episode tests memory.
        yield from ex.hold(c, max(0, self.min_gap_steps() - (self.step_count - self.stage_steps[0])))
        self.events.append((self.step_count, "decision"))
        yield from ex.place(c, MATS[self.variant["start_mat"]], HALF, surface=0.004)
        yield from ex.home(c, self)
