"""press_twice (M(1)), our robosuite analogue of the paper's real-robot Press Twice (Table III: three stages): press
the red button twice, then the green one to confirm. A press leaves no trace on the button, so after the second
press the robot must know that it already pressed once (the choice: how many red presses it makes before the green
one; a policy that stops at random among 1, 2, 3 is right 1/3 of the time).

**The evidence stays inside the local window, by design.** The paper includes Press Twice "for completeness" and
notes a ceiling effect: the local window covers about 85% of each demonstration, and both LingBot-VA and DiM-WAM
reach 100% full-task success. This task keeps that property: the first press (the evidence) lies well inside the
30-frame window (120 control steps at M(1)'s input stride 1) when the second press ends and the decision begins
(~42 steps after it), and the window spans ~85% of a demonstration (~141 steps; the expert waits `SETTLE_STEPS`
at the start, as an operator would before the first press, to make it that long). `evidence_in_window` says so; `dimwam audit`
shows the task's evidence as visible (chance 100%), and the contract tests check it is inside, not outside. It is
not a memory test: a memory-free policy can in principle do it every time.

The paper gives the name and the stage count only; the scene (two fixed buttons whose sides swap with the seed)
is ours (docs/design.md, "Tasks"). One implementation: press_button's counting and verdict with the count fixed
at two, no lamps (nothing is shown: the count is in the instruction)."""
from __future__ import annotations

import dataclasses

from pipeline.tasks import expert as ex
from pipeline.tasks.base import TABLE_TOP_Z
from pipeline.tasks.press_button import PressButton

BUTTONS = ((0.02, -0.12), (0.02, 0.12))  # the red button on one side, the green on the other (the seed's `side`)
JITTER = 0.02  # m, both buttons' shared shift along x
PRESSES = 2  # red presses the instruction asks for
SETTLE_STEPS = 17  # the expert's wait before its first press (see the module docstring: the ~85% coverage)


class PressTwice(PressButton):
    name = "press_twice"
    instruction = "Press the red button twice, then press the green button."
    tmc = "M(1)"  # one key event to keep: the first press
    horizon_steps = 500
    stage_names = ("press_1", "press_2", "confirm")
    memory_variable = "presses"
    n_choices = 3  # confirming after 1, 2 or 3 (or more) red presses
    evidence_in_window = True  # the paper's ceiling effect, kept on purpose (module docstring)

    def build_scene(self):
        self.add_fixture("button_red", BUTTONS[0], (0.025, 0.025, 0.012), (0.8, 0.1, 0.1, 1))
        self.add_fixture("button_green", BUTTONS[1], (0.025, 0.025, 0.012), (0.1, 0.7, 0.2, 1))

    def sample_variant(self, rng):
        return {"count": PRESSES, "side": int(rng.integers(2)), "dx": float(rng.uniform(-JITTER, JITTER))}

    def memory_value(self):
        return self.variant["count"]  # memory_variable "presses": the presses to make, always two

    @classmethod
    def memory_values(cls):
        return (PRESSES,)

    def place_variant(self):
        v = self.variant
        red, green = BUTTONS if v["side"] == 0 else BUTTONS[::-1]
        for name, (x, y) in (("button_red", red), ("button_green", green)):
            self.move_fixture(name, (x + v["dx"], y, TABLE_TOP_Z + self.fixtures[name].half[2]))

    def on_step(self):
        """No lamps to turn off (press_button's cue)."""

    def outcome(self):
        out = super().outcome()  # press_button's verdict at count 2; its choice clipped to the n_choices values
        return dataclasses.replace(out, choice=None if out.choice is None else min(out.choice, self.n_choices))

    def evidence_end(self):
        red = self.presses("button_red")
        return red[0] + 1 if red else None  # the first press: what says "one already done" after the second

    def expert(self):
        c = ex.Cursor(self)
        yield from ex.hold(c, SETTLE_STEPS)
        red, _ = self.button_zone("button_red")
        green, _ = self.button_zone("button_green")
        for _ in range(PRESSES):
            yield from ex.press(c, red)
        self.events.append((self.step_count, "decision"))  # press again or confirm: the first press is in view
        yield from ex.press(c, green)
        yield from ex.home(c, self)
