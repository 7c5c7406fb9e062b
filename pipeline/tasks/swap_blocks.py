"""swap_blocks (M(1)), after RMBench: a red and a blue block stand on two of three identical pads in a row; the
robot swaps them through the free pad (red to the free pad, blue to red's pad, red to blue's pad) and then
presses the button once.

What must be remembered: the original layout, and with it how many moves are done. Every scene on the way is a
legal start layout with one free pad, and the free pad visits all three pads (f, then red's pad, then blue's
pad, then f again). After the third move the robot has just carried red from one pad to the free one, which is
exactly what the first move of the episode that *started* from the layout reached after move 2 looks like. So
at the decision (press the button, or go on moving) the local window is consistent with two start layouts —
"three moves done, press" and "one move done, continue" — and only the remembered original layout tells them
apart (chance 1/2 without memory). The value is the start layout; the choice is the start layout the robot acted
on, read off the layout at its first press with the two blocks exchanged back.

Evidence interval: from the start until the arm arrives over red for the last move. The original layout is in
view until move 1; after that, the motions of moves 1 and 2 (blue moving, the arm coming back from the pad blue
was put on) still tell which moves are done, until the arm is over red again.

Every move puts its block at a pose drawn like the start poses (±1 cm, ±0.2 rad): otherwise a block the robot
has placed would sit exactly on its pad's centre, and "both blocks centred" would tell three moves from one.
"""
from __future__ import annotations

import numpy as np

from pipeline.tasks import expert as ex
from pipeline.tasks.base import MemoryTaskEnv, Outcome

PADS = ((0.06, -0.15), (0.06, 0.0), (0.06, 0.15))
BUTTON = (-0.15, 0.0)
JITTER = 0.01  # m, block position noise on its pad (modest, as RMBench)
HALF = 0.02  # block half-size (m)
RED, BLUE = (0.85, 0.15, 0.1, 1), (0.15, 0.3, 0.85, 1)
# steps the arm hovers after each move before the next one (or the press): long enough that the decision after
# the last move is always outside the local window, so the last pause is never longer than the others
PAUSE = 32
# start layouts: (red's pad, blue's pad); the free pad is the remaining one
LAYOUTS = tuple((r, b) for r in range(len(PADS)) for b in range(len(PADS)) if r != b)


class SwapBlocks(MemoryTaskEnv):
    name = "swap_blocks"
    instruction = "Swap the red and blue blocks using the free pad, then press the button."
    tmc = "M(1)"
    horizon_steps = 800
    stage_names = ("move_1", "move_2", "move_3", "press_button")
    memory_variable = "start_layout"
    # The start layout has 6 values, but at the decision the scene leaves only two of them possible (one move
    # done or three): the chance of a memoryless policy is 1/2.
    n_choices = 2
    pads = PADS  # the pads' table xy (line_swap and triangle_swap lay them out in a line and a triangle)

    def build_scene(self):
        for i, xy in enumerate(self.pads):
            self.add_fixture(f"pad{i}", xy, (0.04, 0.04, 0.002), (0.45, 0.5, 0.6, 1))
        self.add_fixture("button", BUTTON, (0.025, 0.025, 0.012), (0.8, 0.1, 0.1, 1))
        self.add_block("red", HALF, RED)
        self.add_block("blue", HALF, BLUE)

    def sample_variant(self, rng):
        layout = int(rng.integers(len(LAYOUTS)))
        return {"layout": layout, "red_pad": LAYOUTS[layout][0], "blue_pad": LAYOUTS[layout][1],
                "free_pad": 3 - sum(LAYOUTS[layout]), "jitter": rng.uniform(-JITTER, JITTER, 4).tolist(),
                "yaw": rng.uniform(-0.2, 0.2, 2).tolist(),
                # where on the pad, and at what yaw, each of the three moves puts its block: drawn like the start
                # poses, so that a block the robot has placed looks no different from one that has not moved
                "place_jitter": rng.uniform(-JITTER, JITTER, (3, 2)).tolist(),
                "place_yaw": rng.uniform(-0.2, 0.2, 3).tolist()}

    def place_variant(self):
        v = self.variant
        self.set_block_pose("red", np.array(self.pads[v["red_pad"]]) + v["jitter"][:2], v["yaw"][0])
        self.set_block_pose("blue", np.array(self.pads[v["blue_pad"]]) + v["jitter"][2:], v["yaw"][1])
        self.stacked = False
        self.press_layout = None  # the layout when the button was first pressed
        self.first_mover = None  # the block moved first (onto the free pad)
        self.last_move_over = None  # the step the arm arrived over the first mover again (evidence end)

    def pad_of(self, block) -> int | None:
        for i in range(len(self.pads)):
            if self.block_on(block, f"pad{i}"):
                return i
        return None

    def layout(self) -> tuple[int | None, int | None]:
        return self.pad_of("red"), self.pad_of("blue")

    def resting_on_other(self) -> bool:
        """Whether a block that is not held sits on the other one (carrying one over the other is fine)."""
        for a, b in (("red", "blue"), ("blue", "red")):
            pa, pb = self.body_pos(a), self.body_pos(b)
            if (np.linalg.norm(pa[:2] - pb[:2]) < 1.5 * HALF and pa[2] > pb[2] + HALF
                    and not self.block_grasped(a)):
                return True
        return False

    def update_stage(self):
        v = self.variant
        self.stacked = self.stacked or self.resting_on_other()
        red, blue = self.layout()
        presses = self.presses("button")
        if presses and self.press_layout is None:
            self.press_layout = (red, blue)
        if self.stage == 0:
            # either block may go first (the expert moves red first); the stages then follow the first mover
            if red == v["free_pad"] and blue == v["blue_pad"]:
                self.first_mover = "red"
                self.advance_stage()
            elif blue == v["free_pad"] and red == v["red_pad"]:
                self.first_mover = "blue"
                self.advance_stage()
        elif self.stage == 1:
            first_pad = {"red": red, "blue": blue}
            start = {"red": v["red_pad"], "blue": v["blue_pad"]}
            other = "blue" if self.first_mover == "red" else "red"
            if first_pad[self.first_mover] == v["free_pad"] and first_pad[other] == start[self.first_mover]:
                self.advance_stage()
        elif self.stage == 2:
            over = np.linalg.norm(self.eef_pos()[:2] - self.body_pos(self.first_mover)[:2]) < 0.02
            if self.last_move_over is None and over:
                self.last_move_over = self.step_count
            if red == v["blue_pad"] and blue == v["red_pad"]:
                self.advance_stage()
        elif self.stage == 3 and any(t >= self.stage_steps[2] for t in presses):
            self.advance_stage()


    def outcome(self):
        v = self.variant
        swapped = self.layout() == (v["blue_pad"], v["red_pad"])
        success = self.stage == 4 and len(self.presses()) == 1 and not self.stacked and swapped
        choice = None
        if self.press_layout is not None and None not in self.press_layout and self.press_layout[0] != self.press_layout[1]:
            red, blue = self.press_layout
            choice = LAYOUTS.index((blue, red))  # the start layout whose swap the robot declared done
        return Outcome(success=success, stages_done=self.stage, n_stages=4, choice=choice,
                       extra={"stacked": self.stacked, "presses": len(self.presses())})

    def evidence_end(self):
        if self.last_move_over is not None:
            return self.last_move_over
        return self.stage_steps[1] if len(self.stage_steps) > 1 else None

    def memory_value(self):
        return self.variant["layout"]  # the start layout, 0-5 (memory_variable "start_layout")

    @classmethod
    def memory_values(cls):
        return tuple(range(len(LAYOUTS)))

    def _move(self, c, k, block, pad):
        """Move k (0-2): `block` onto `pad`, at the pose drawn for this move."""
        v = self.variant
        yield from ex.pick(c, self.body_pos(block)[:2], HALF, ex.block_yaw(self.body_quat_xyzw(block)))
        yield from ex.place(c, np.array(self.pads[pad]) + v["place_jitter"][k], HALF, surface=0.004,
                            yaw=v["place_yaw"][k])

    def expert(self):
        v = self.variant
        c = ex.Cursor(self)
        # Every move ends with the same pause above the pad it filled: after the last one, the pause is where the
        # robot decides (press, or move on), so a pause after the last move only would give the answer away.
        yield from self._move(c, 0, "red", v["free_pad"])
        yield from ex.hold(c, PAUSE)
        yield from self._move(c, 1, "blue", v["red_pad"])
        yield from ex.hold(c, PAUSE)
        yield from self._move(c, 2, "red", v["blue_pad"])
        # The decision must come after the evidence has left the local window (docs/design.md, "Tasks"): the pause
        # is long enough for that (the hold would only stretch it if a move were unusually quick; not seen in
        # 100 seeds).
        yield from self._decide_and_press(c, self.last_move_over)

    def _decide_and_press(self, c, evidence_end: int):
        """The last pause (at least PAUSE, longer if the evidence that ended at `evidence_end` were still in the
        window), the decision, the press, home."""
        yield from ex.hold(c, max(PAUSE, self.min_gap_steps() - (self.step_count - evidence_end)))
        self.events.append((self.step_count, "decision"))
        top, _ = self.button_zone("button")
        yield from ex.press(c, top)
        yield from ex.gripper(c, ex.GRIPPER_OPEN)
        yield from ex.home(c, self)
