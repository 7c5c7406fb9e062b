"""triangle_swap (M(1)), our robosuite analogue of the paper's real-robot Triangle Swap (Table III: six stages,
spatial memory across swaps): line_swap with its three pads at the corners of a triangle instead of in a row.
Every pad is then next to both others, so no move crosses a pad and the three carry directions differ; the rules,
stages, memory variable (the start layout; chance 1/2 at the press), evidence and verdict are line_swap's.

The paper gives the name and the stage count only; the layout is ours (docs/design.md, "Tasks")."""
from __future__ import annotations

from pipeline.tasks.line_swap import LineSwap

# a triangle in front of the button (-0.15, 0): the far corner on the centre line, the near two at its sides
TRIANGLE = ((0.11, 0.0), (-0.03, -0.13), (-0.03, 0.13))


class TriangleSwap(LineSwap):
    name = "triangle_swap"
    pads = TRIANGLE
