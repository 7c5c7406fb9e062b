"""line_swap (M(1)), our robosuite analogue of the paper's real-robot Line Swap (Table III: six stages, spatial
memory across swaps): swap_blocks' scene (a red and a blue block on two of three identical pads in a row, a
button) with the swap made twice. The robot swaps the blocks through the free pad (three moves), swaps them back
the same way (three more), and then presses the button once. The six moves are the stages; the press, which says
"done", is what a success needs beyond them.

What must be remembered: how many moves are done, which only the start layout tells. The swap back ends in the
start layout, and its three moves are exactly the first swap of the episode that *started* from the swapped
layout (the same blocks, from the same pads, to the same pads). So after the sixth move the local window is
consistent with "six moves done: press" and "three done: swap back" (and after the third, the other way round),
and only the remembered start, or the first swap long out of view, tells them apart (chance 1/2 without memory).
The value is the start layout; the choice is the layout at the robot's first press, the one it declared to be
the start (swap_blocks reads its choice the same way).

Evidence interval: from the start until the first block of the swap back leaves its pad (up to then the arm's
pause after the first swap, unlike the start's arm at home, is in view). The swap back takes ~350 steps, more
than the M(1) window's 128 (`min_gap_steps`); the expert pauses `PAUSE` steps after every move, the last one
too, so that no pause gives the count away, marks the decision and presses.

Verdict: the layout is read whenever both blocks rest on pads; each stage is the next layout of a swap through
the free pad, either block moving first in each swap (the expert moves red first); any other resting layout ends
the count for good (`out_of_order`), as does a block left resting on the other (`stacked`). Success: six stages,
then exactly one press, none before. The paper gives the name and the stage count only; the scene and the
stages are ours (docs/design.md, "Tasks"). triangle_swap is this task with the pads in a triangle.
"""
from __future__ import annotations

from pipeline.tasks import expert as ex
from pipeline.tasks.base import TABLE_TOP_Z, Outcome
from pipeline.tasks.swap_blocks import HALF, JITTER, LAYOUTS, PAUSE, SwapBlocks

MOVES = 6


def swap_layouts(layout, first: str, free: int) -> list[tuple[int, int]]:
    """The three layouts (red's pad, blue's pad) a swap through pad `free` passes, `first` ('red' or 'blue')
    moving first: first -> free, the other -> first's pad, first -> the other's pad."""
    red, blue = layout
    if first == "red":
        return [(free, blue), (free, red), (blue, red)]
    return [(red, free), (blue, free), (blue, red)]


class LineSwap(SwapBlocks):
    name = "line_swap"
    instruction = ("Swap the red and blue blocks using the free pad, swap them back the same way, then press the "
                   "button.")
    tmc = "M(1)"
    horizon_steps = 1400  # the expert takes ~960 steps
    stage_names = tuple(f"move_{k}" for k in range(1, MOVES + 1))
    memory_variable = "start_layout"
    n_choices = 2  # at the press the window leaves two start layouts possible (six moves done or three)

    def sample_variant(self, rng):
        v = super().sample_variant(rng)
        # where on the pad, and at what yaw, each of the six moves puts its block (drawn like the start poses)
        v["place_jitter"] = rng.uniform(-JITTER, JITTER, (MOVES, 2)).tolist()
        v["place_yaw"] = rng.uniform(-0.2, 0.2, MOVES).tolist()
        return v

    def place_variant(self):
        super().place_variant()
        v = self.variant
        start = (v["red_pad"], v["blue_pad"])
        # every sequence of six layouts the instruction allows: each swap's first mover, red or blue
        self.sequences = []
        for a in ("red", "blue"):
            first = swap_layouts(start, a, v["free_pad"])
            for b in ("red", "blue"):
                self.sequences.append([start] + first + swap_layouts(first[-1], b, v["free_pad"]))
        self.out_of_order = False
        self.swap_back_lift = None  # the step the first block of the swap back left its pad (evidence end)

    def update_stage(self):
        self.stacked = self.stacked or self.resting_on_other()
        red, blue = self.layout()
        if self.press_layout is None and self.presses("button"):
            self.press_layout = (red, blue)
        if self.stage == 3 and self.swap_back_lift is None and any(
                self.body_pos(b)[2] > TABLE_TOP_Z + 0.004 + HALF + 0.01 for b in ("red", "blue")):
            self.swap_back_lift = self.step_count
        if self.out_of_order or self.stage == MOVES or None in (red, blue) or red == blue:
            return
        if self.block_grasped("red") or self.block_grasped("blue"):
            return
        layout, k = (red, blue), self.stage
        nxt = [s for s in self.sequences if s[k + 1] == layout]
        if nxt:
            self.sequences = nxt
            self.advance_stage()
        elif not any(s[k] == layout for s in self.sequences):
            self.out_of_order = True  # a layout off the instruction's path: no stage counts after it

    def outcome(self):
        presses = self.presses("button")
        after = self.stage == MOVES and len(presses) == 1 and presses[0] >= self.stage_steps[-1]
        success = after and not self.stacked and not self.out_of_order
        choice = None
        if self.press_layout is not None and None not in self.press_layout and self.press_layout[0] != self.press_layout[1]:
            choice = LAYOUTS.index(self.press_layout)  # the layout the robot declared to be the start
        return Outcome(success=success, stages_done=self.stage, n_stages=MOVES, choice=choice,
                       extra={"stacked": self.stacked, "presses": len(presses), "out_of_order": self.out_of_order})

    def evidence_end(self):
        return self.swap_back_lift

    def expert(self):
        v = self.variant
        c = ex.Cursor(self)
        red, blue, free = v["red_pad"], v["blue_pad"], v["free_pad"]
        moves = [("red", free), ("blue", red), ("red", blue),  # the swap: red ends on blue's pad
                 ("red", free), ("blue", blue), ("red", red)]  # and back
        for k, (block, pad) in enumerate(moves):
            yield from self._move(c, k, block, pad)
            if k < MOVES - 1:
                yield from ex.hold(c, PAUSE)
        # the decision (press, or swap back) must come after the evidence has left the local window: the swap back
        # takes longer than that, so the usual pause is enough (the hold would only stretch it if it were not)
        yield from self._decide_and_press(c, self.swap_back_lift)

