"""observe_and_pick_up (M(1)), after RMBench: a target block is shown on a display pad for 1 s and then taken
away (moved below the table); three candidate blocks of different colours stand in fixed slots, in an order
drawn per episode. The robot picks up the candidate of the target's colour and lifts it.

What must be remembered: the colour of the target. Once the display is empty, the three candidates carry no
hint of which one was shown (chance 1/3 without memory). The choice is the colour of the first candidate the
robot lifts.

Evidence interval: the display, steps [0, CUE_STEPS). As in RMBench, the arm must stay still while the target
is shown: moving it before the target is hidden fails the episode.
"""
from __future__ import annotations

import numpy as np

from pipeline.tasks import expert as ex
from pipeline.tasks.base import TABLE_TOP_Z, MemoryTaskEnv, Outcome

COLOURS = {"red": (0.85, 0.15, 0.1, 1), "green": (0.15, 0.7, 0.2, 1), "blue": (0.15, 0.3, 0.85, 1)}
COLOUR_NAMES = tuple(COLOURS)
SLOTS = ((0.04, -0.15), (0.04, 0.0), (0.04, 0.15))
DISPLAY = (0.22, 0.0)
HIDDEN = (0.22, 0.0, TABLE_TOP_Z - 0.3)  # below the table top: out of every camera's view
CUE_STEPS = 20  # the target is shown for 1 s; the robot must not move before it is hidden (as RMBench)
READY = (-0.04, 0.0, TABLE_TOP_Z + 0.2)  # where the arm waits, not over any candidate
JITTER = 0.01  # m, candidate position noise on its slot (modest, as RMBench)
HALF = 0.02  # block half-size (m)
LIFT = 0.10  # m the target's centre must rise above its resting height
LIFTED = 0.05  # m a candidate must rise to count as the one picked (the choice)
STILL_TOL = 0.01  # m the gripper may drift while the target is shown


class ObserveAndPickUp(MemoryTaskEnv):
    name = "observe_and_pick_up"
    instruction = "Watch the block on the display, then pick up the block of the same colour."
    tmc = "M(1)"
    horizon_steps = 500
    stage_names = ("observe", "grasp", "lift")
    memory_variable = "target_colour"
    n_choices = len(COLOURS)

    def build_scene(self):
        self.add_fixture("display", DISPLAY, (0.04, 0.04, 0.004), (0.25, 0.25, 0.28, 1))
        self.add_fixture("cue", DISPLAY, (HALF, HALF, HALF), COLOURS["red"], collide=False, z=0.008 + HALF)
        for i, xy in enumerate(SLOTS):
            self.add_block(f"cand{i}", HALF, COLOURS[COLOUR_NAMES[i]])

    def sample_variant(self, rng):
        order = [int(k) for k in rng.permutation(len(COLOURS))]  # colour index per slot
        target = int(rng.integers(len(COLOURS)))
        return {"target_colour": target, "slot_colours": order, "target_slot": order.index(target),
                "jitter": rng.uniform(-JITTER, JITTER, 2 * len(SLOTS)).tolist(),
                "yaw": rng.uniform(-0.2, 0.2, len(SLOTS)).tolist()}

    def place_variant(self):
        v = self.variant
        for i, xy in enumerate(SLOTS):
            self.set_rgba(f"cand{i}", COLOURS[COLOUR_NAMES[v["slot_colours"][i]]])
            self.set_block_pose(f"cand{i}", np.array(xy) + v["jitter"][2 * i:2 * i + 2], v["yaw"][i])
        self.set_rgba("cue", COLOURS[COLOUR_NAMES[v["target_colour"]]])
        self.move_fixture("cue", (DISPLAY[0], DISPLAY[1], TABLE_TOP_Z + self.fixtures["cue"].z))
        self.cue_off_step = None
        self.eef_start = self.eef_pos()
        self.rest_z = None
        self.moved_early = False
        self.first_lifted = None  # slot of the first candidate lifted (the choice)

    def on_step(self):
        if self.cue_off_step is None:
            if np.linalg.norm(self.eef_pos() - self.eef_start) > STILL_TOL:
                self.moved_early = True
            if self.step_count >= CUE_STEPS:
                self.move_fixture("cue", HIDDEN)
                self.cue_off_step = self.step_count

    def update_stage(self):
        if self.rest_z is None:
            self.rest_z = [self.body_pos(f"cand{i}")[2] for i in range(len(SLOTS))]
        if self.first_lifted is None:
            for i in range(len(SLOTS)):
                if self.body_pos(f"cand{i}")[2] > self.rest_z[i] + LIFTED:
                    self.first_lifted = i
                    break
        target = f"cand{self.variant['target_slot']}"
        if self.stage == 0 and self.cue_off_step is not None and not self.moved_early:
            self.advance_stage()
        elif self.stage == 1 and self.block_grasped(target):
            self.advance_stage()
        elif (self.stage == 2 and self.block_grasped(target)
              and self.body_pos(target)[2] > self.rest_z[self.variant["target_slot"]] + LIFT):
            self.advance_stage()


    def outcome(self):
        v = self.variant
        choice = None if self.first_lifted is None else v["slot_colours"][self.first_lifted]
        success = self.stage == 3 and self.first_lifted == v["target_slot"] and not self.moved_early
        return Outcome(success=success, stages_done=self.stage, n_stages=3, choice=choice,
                       extra={"moved_early": self.moved_early})

    def evidence_end(self):
        return CUE_STEPS

    def expert(self):
        c = ex.Cursor(self)
        yield from ex.hold(c, CUE_STEPS)  # still while the target is shown
        yield from ex.move(c, READY, 0.0)
        # The decision (which candidate) must come after the target has left the local window
        # (docs/design.md, "Tasks"): wait at the ready pose until it has.
        yield from ex.hold(c, max(0, self.min_gap_steps() - (self.step_count - CUE_STEPS)))
        self.events.append((self.step_count, "decision"))
        name = f"cand{self.variant['target_slot']}"
        yield from ex.pick(c, self.body_pos(name)[:2], HALF, ex.block_yaw(self.body_quat_xyzw(name)))
        yield from ex.move(c, [c.pos[0], c.pos[1], TABLE_TOP_Z + 0.2], speed=ex.SLOW)
        yield from ex.hold(c, 10)
