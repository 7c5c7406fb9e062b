"""press_button (M(n)), after RMBench: lamps show a count (1-3) at the start and then go dark; the robot presses
the red button exactly that many times, then the green one to confirm. The count is visible only at the start,
and presses look alike: the robot must remember the count and how many presses it made (chance 1/3)."""
from __future__ import annotations

from pipeline.tasks import expert as ex
from pipeline.tasks.base import MemoryTaskEnv, Outcome

LAMPS = ((0.22, -0.07), (0.22, 0.0), (0.22, 0.07))
LAMP_ON, LAMP_OFF = (1.0, 0.85, 0.1, 1), (0.2, 0.2, 0.2, 1)
RED, GREEN = (0.0, -0.12), (0.0, 0.12)
CUE_STEPS = 20  # the count is shown for 1 s; the robot must not move before it is hidden (as RMBench)


class PressButton(MemoryTaskEnv):
    name = "press_button"
    instruction = "Press the red button as many times as the lamps showed, then press the green button."
    tmc = "M(n)"
    horizon_steps = 700
    stage_names = ("press_1", "press_2", "press_3", "confirm")  # only the first `count` presses apply
    memory_variable = "count"
    n_choices = len(LAMPS)

    def build_scene(self):
        for i, xy in enumerate(LAMPS):
            self.add_fixture(f"lamp{i}", xy, (0.02, 0.02, 0.004), LAMP_OFF, collide=False)
        self.add_fixture("button_red", RED, (0.025, 0.025, 0.012), (0.8, 0.1, 0.1, 1))
        self.add_fixture("button_green", GREEN, (0.025, 0.025, 0.012), (0.1, 0.7, 0.2, 1))

    def sample_variant(self, rng):
        return {"count": int(rng.integers(1, len(LAMPS) + 1))}

    @classmethod
    def memory_values(cls):
        return tuple(range(1, len(LAMPS) + 1))

    def place_variant(self):
        self.cue_off_step = None
        for i in range(len(LAMPS)):
            self.set_rgba(f"lamp{i}", LAMP_ON if i < self.variant["count"] else LAMP_OFF)

    def on_step(self):
        if self.cue_off_step is None and self.step_count >= CUE_STEPS:
            for i in range(len(LAMPS)):
                self.set_rgba(f"lamp{i}", LAMP_OFF)
            self.cue_off_step = self.step_count

    def _counts(self):
        confirm = self.presses("button_green")
        first = confirm[0] if confirm else None
        red = [t for t in self.presses("button_red") if first is None or t < first]
        return len(red), first

    def update_stage(self):
        n, confirm = self._counts()
        count = self.variant["count"]
        if n > count:
            self.stage = min(self.stage, count)  # too many presses: the count stage can no longer be completed
            return
        self.stage = n + (1 if confirm is not None and n == count else 0)

    def outcome(self):
        n, confirm = self._counts()
        count = self.variant["count"]
        success = confirm is not None and n == count and len(self.presses("button_red")) == n
        done = min(n, count) + (1 if success else 0)
        return Outcome(success=success, stages_done=done, n_stages=count + 1, choice=n if confirm is not None else None)

    def evidence_end(self):
        return CUE_STEPS

    def expert(self):
        c = ex.Cursor(self)
        yield from ex.hold(c, CUE_STEPS)
        red, _ = self.button_zone("button_red")
        green, _ = self.button_zone("button_green")
        for k in range(self.variant["count"]):
            yield from ex.press(c, red)
            if k == 0:
                # The first decision (press again or confirm) must come after the count has left the local
                # window (docs/design.md, "Tasks"): hover above the red button until it has.
                yield from ex.hold(c, max(0, self.min_gap_steps() - (self.step_count - CUE_STEPS)))
                self.events.append((self.step_count, "decision"))
        yield from ex.press(c, green)
        yield from ex.home(c, self)
