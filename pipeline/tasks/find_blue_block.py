"""find_blue_block (M(1)), our robosuite analogue of the paper's real-robot Find Blue Block (Table III: four stages,
cross-stage identity): cover_blocks' scene and covers, cut to one uncovering. A red, a green and a blue block stand
in a row in an order drawn per episode; the robot covers them from left to right, each with the cover in front of
it, and then lifts the cover that hides the blue block and puts it back on its spot.

What must be remembered: which cover hides blue (1 of 3, chance 1/3), the identity of an object across stages.
Once the third block is covered the covers look alike and no colour is in view. The choice is the first cover
lifted after all three were covered.

Evidence interval: from the start until the third cover rests over its block (until then the colours in view
say where blue is, also by elimination once blue's own cover is down). The expert waits at cover_blocks' ready
pose, over no cover, until the evidence has left the local window at the M(1) input stride (`min_gap_steps`:
128 steps at frame stride 4), marks the decision, and uncovers blue's block.

The verdict is cover_blocks' (the states the instruction passes through, in order, and nothing else: none; left;
left, middle; all three; all but blue's), so a cover lifted out of turn, or a wrong cover lifted and put back,
ends the count (`out_of_order`). The paper gives the name and the four stages only; the scene and stages are
ours (docs/design.md, "Tasks"). One implementation: this is `CoverBlocks` with its uncovering order cut to blue.
"""
from __future__ import annotations

from pipeline.tasks.cover_blocks import COLOUR_NAMES, SLOTS, CoverBlocks

BLUE = COLOUR_NAMES.index("blue")


class FindBlueBlock(CoverBlocks):
    name = "find_blue_block"
    instruction = ("Cover the blocks from left to right, each with the cover in front of it, then uncover the "
                   "blue block.")
    tmc = "M(1)"  # one fact to keep: where blue is
    horizon_steps = 1000  # the expert takes ~650 steps, ~800 at --frame-stride 8 (its hold doubles)
    stage_names = ("cover_left", "cover_middle", "cover_right", "uncover_blue")
    memory_variable = "blue_slot"
    n_choices = len(SLOTS)

    def sample_variant(self, rng):
        v = super().sample_variant(rng)  # the colour order (uniform over the six) and the poses, as cover_blocks
        v["blue_slot"] = v["slot_colours"].index(BLUE)
        return v

    @classmethod
    def memory_values(cls):
        return tuple(range(len(SLOTS)))

    def uncover_order(self) -> list[int]:
        return [self.variant["blue_slot"]]

    def choice_order(self) -> int | None:
        """The slot of the first cover lifted once all three were covered (None before)."""
        return self.lift_order[0] if self.lift_order else None
