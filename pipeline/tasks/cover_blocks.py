"""cover_blocks (M(n)), after RMBench's cover_blocks: a red, a green and a blue block stand in a row, in a colour
order drawn per episode, each with a cover on the table in front of it (nearer the robot). The robot covers the
blocks from left to right (its own left: +y), each with the cover in front of it, and then uncovers them in the
order red, green, blue, putting each cover back on its spot.

What must be remembered: which colour is under which cover. Once the third block is covered, the three covers
look alike and the scene shows no colour; the robot must lift red's cover first, then green's. A policy without
memory picks red's cover with chance 1/3 and then green's with 1/2: 1/6 for the whole order, the chance of the
memory variable (the colour order, one of the six permutations). The choice is the colour order the robot's
uncovering implies: the first cover it lifts taken as red's, the second as green's, the third as blue's.

Evidence interval: from the start until the third cover rests, released, over its block. The expert then holds
the arm at a fixed ready pose, not over any cover, until the evidence has left the local window at the M(n)
input stride (`min_gap_steps`), marks the decision, and uncovers.

Where ours differs from RMBench's (docs/design.md, "Tasks"):
- one Panda instead of two arms (RMBench hands each cover to the arm on its side);
- a cover is a hollow box, open below, with a knob on its lid, welded in one body (`Block.parts`: 7.4 cm
  square, 5.2 cm tall, a 2.4 cm knob the gripper takes, weighted so that the centre of mass is near the grasp;
  1.3 cm clearance around a 4 cm block), not RMBench's mesh cup, and it is put back on its own spot when
  lifted, not set down beside the block;
- the verdict as RMBench's state transitions: the covered blocks, read whenever every cover rests released over
  its block or away from it, must pass through exactly the states the instruction's order gives (none; left;
  left, middle; all three; all but red's; blue's only; none), each stage being the next state, and any other
  state ends the count for good (`out_of_order`). Ours is stricter in one way: a stage also needs every cover
  lifted so far to have been lifted in the order red, green, blue, so that a wrong cover lifted and put back
  over its block, which RMBench's states do not see, is no recovery (the choice shows it too).
"""
from __future__ import annotations

import itertools

import numpy as np

from pipeline.tasks import expert as ex
from pipeline.tasks.base import MemoryTaskEnv, Outcome, TABLE_TOP_Z

COLOURS = {"red": (0.85, 0.15, 0.1, 1), "green": (0.15, 0.7, 0.2, 1), "blue": (0.15, 0.3, 0.85, 1)}
COLOUR_NAMES = tuple(COLOURS)
ORDERS = tuple(itertools.permutations(range(len(COLOURS))))  # colour index per slot: the memory variable's values
SLOTS = ((0.08, 0.15), (0.08, 0.0), (0.08, -0.15))  # blocks, left to right from the robot's view (+y is its left)
SPOTS = tuple((-0.10, y) for _, y in SLOTS)  # where each slot's cover starts and is put back, nearer the robot
JITTER = 0.01  # m, position noise of a block on its slot and of a cover on its spot (modest, as RMBench)
YAW = 0.2  # rad, yaw noise of blocks and covers
HALF = 0.02  # block half-size (m)
# the cover in its body frame, origin at mid height: four walls (0.4 cm thick, 4.6 cm high inside) under a lid
# (0.6 cm), and a knob on the lid (2.4 x 2.4 x 3 cm). 1.3 cm clearance between a wall and a centred block.
COVER_HALF = 0.041  # half the full height, knob included (8.2 cm)
INNER, WALL = 0.033, 0.004
WALL_Z, WALL_H = -0.018, 0.023  # walls from the table (-0.041) up to the lid (+0.005)
KNOB_Z = 0.026  # knob centre above the body origin
COVER_PARTS = (((0.0, 0.0, 0.008), (INNER + WALL, INNER + WALL, 0.003)),  # lid
               ((INNER + WALL / 2, 0.0, WALL_Z), (WALL / 2, INNER + WALL, WALL_H)),
               ((-INNER - WALL / 2, 0.0, WALL_Z), (WALL / 2, INNER + WALL, WALL_H)),
               ((0.0, INNER + WALL / 2, WALL_Z), (INNER, WALL / 2, WALL_H)),
               ((0.0, -INNER - WALL / 2, WALL_Z), (INNER, WALL / 2, WALL_H)),
               ((0.0, 0.0, KNOB_Z), (0.012, 0.012, 0.015)))  # knob
# a light shell and a weighted knob (78 g in all): the centre of mass 3.5 mm below the knob's centre, near the
# grasp. With one density (38 g, centre of mass 3 cm below the grasp) the cover swung in the fingers, and replaying
# an episode's float32 actions ended up to 5e-4 away from the expert's final state (blocks: ~3e-8)
COVER_DENSITIES = (100,) * 5 + (4000,)
COVER_RGBA = (0.55, 0.55, 0.58, 1)
GRASP_YAW = 0.0  # the fingers close along y (a quarter turn was no steadier in the replay check)
GRASP_SETTLE = 12  # steps to wait over a knob before closing: the arm's lag there shrinks below 0.5 mm
CARRY = 0.16  # m above the table for the eef while carrying a cover: its rim then clears a block by 5 cm
READY = (-0.02, 0.0, TABLE_TOP_Z + 0.22)  # where the arm waits out the window, over no cover
COVER_TOL = 0.02  # m, a cover counts as covering its block with its centre this close to the block's
AWAY = 0.06  # m, and as off it this far away (a cover down over a block is within the 1.3 cm clearance)
LIFTED = 0.03  # m a cover must rise above resting to count as lifted (the choice)


class CoverBlocks(MemoryTaskEnv):
    name = "cover_blocks"
    instruction = ("Cover the blocks from left to right, each with the cover in front of it, then uncover them in "
                   "the order red, green, blue.")
    tmc = "M(n)"
    horizon_steps = 1400  # the expert takes ~1,000 steps, ~1,250 at --frame-stride 8 (its hold doubles)
    stage_names = ("cover_left", "cover_middle", "cover_right", "uncover_red", "uncover_green", "uncover_blue")
    memory_variable = "colour_order"
    n_choices = len(ORDERS)  # 6: red's cover 1 of 3, then green's 1 of 2

    def build_scene(self):
        for i in range(len(SLOTS)):
            self.add_block(f"block{i}", HALF, COLOURS[COLOUR_NAMES[i]])
            self.add_block(f"cover{i}", COVER_HALF, COVER_RGBA, parts=COVER_PARTS, densities=COVER_DENSITIES)

    def sample_variant(self, rng):
        order = int(rng.integers(len(ORDERS)))
        return {"colour_order": order, "slot_colours": list(ORDERS[order]),
                "jitter": rng.uniform(-JITTER, JITTER, (2, len(SLOTS), 2)).tolist(),
                "yaw": rng.uniform(-YAW, YAW, (2, len(SLOTS))).tolist()}

    def place_variant(self):
        v = self.variant
        for i in range(len(SLOTS)):
            self.set_rgba(f"block{i}", COLOURS[COLOUR_NAMES[v["slot_colours"][i]]])
            self.set_block_pose(f"block{i}", np.array(SLOTS[i]) + v["jitter"][0][i], v["yaw"][0][i])
            self.set_block_pose(f"cover{i}", np.array(SPOTS[i]) + v["jitter"][1][i], v["yaw"][1][i])
        self.all_covered = False  # whether all three blocks have been covered at once
        self.out_of_order = False  # whether the scene left the instruction's path (no stage counts after that)
        self.lift_order: list[int] = []  # slots whose covers were lifted since then, in order

    def uncover_order(self) -> list[int]:
        """The slots in the order the instruction uncovers them: red's, green's, blue's."""
        return [self.variant["slot_colours"].index(k) for k in range(len(COLOURS))]

    def resting(self, cover) -> bool:
        return bool(self.body_pos(cover)[2] < TABLE_TOP_Z + COVER_HALF + 0.01) and not self.block_grasped(cover)

    def _offset(self, i) -> float:
        return float(np.linalg.norm(self.body_pos(f"cover{i}")[:2] - self.body_pos(f"block{i}")[:2]))

    def covered(self) -> set[int]:
        """Slots whose block has its cover resting, released, over it."""
        return {i for i in range(len(SLOTS)) if self._offset(i) < COVER_TOL and self.resting(f"cover{i}")}

    def uncovered(self) -> set[int]:
        """Slots whose cover rests, released, away from the block."""
        return {i for i in range(len(SLOTS)) if self._offset(i) > AWAY and self.resting(f"cover{i}")}

    def state(self) -> frozenset | None:
        """The covered slots, once every cover rests released either over its block or away from it; None while
        one is held or in between (RMBench's check reads a state only then, too)."""
        covered, away = self.covered(), self.uncovered()
        return frozenset(covered) if len(covered) + len(away) == len(SLOTS) else None

    def path(self) -> list[frozenset]:
        """The states the instruction passes through: none, left, left and middle, all three covered, then one
        fewer each time in `uncover_order` (red, green, blue; find_blue_block: blue's only)."""
        n, order = len(SLOTS), self.uncover_order()
        return ([frozenset(range(k)) for k in range(n + 1)]
                + [frozenset(range(n)) - frozenset(order[:k]) for k in range(1, len(order) + 1)])

    def update_stage(self):
        n = len(SLOTS)
        covered = self.covered()
        self.all_covered = self.all_covered or covered == set(range(n))
        if self.all_covered:  # the choice: the order of the lifts once every block was covered, in any order
            for i in range(n):
                if i not in self.lift_order and self.body_pos(f"cover{i}")[2] > TABLE_TOP_Z + COVER_HALF + LIFTED:
                    self.lift_order.append(i)
        state, path = self.state(), self.path()
        if state is None or self.out_of_order or self.stage == len(path) - 1:
            return
        # a stage counts only as the next state on the instruction's path (issue 28); any other state ends the
        # count for good, as in RMBench. In addition (ours), every cover lifted so far must have been lifted in
        # the instruction's order: a wrong cover lifted and put back over its block is no recovery.
        in_order = self.lift_order == self.uncover_order()[:len(self.lift_order)]
        if state == path[self.stage + 1] and in_order:
            self.advance_stage()
        elif state != path[self.stage] or not in_order:
            self.out_of_order = True

    def choice_order(self) -> int | None:
        """The colour order the robot's uncovering implies (first lifted: red's, second: green's), once it has
        lifted two covers (None before)."""
        if len(self.lift_order) < 2:
            return None
        first, second = self.lift_order[:2]
        colours = [2] * len(SLOTS)
        colours[first], colours[second] = 0, 1
        return ORDERS.index(tuple(colours))

    def outcome(self):
        n = len(self.stage_names)
        choice = self.choice_order()
        success = self.stage == n and choice == self.memory_value()
        return Outcome(success=success, stages_done=self.stage, n_stages=n, choice=choice,
                       extra={"lift_order": list(self.lift_order), "out_of_order": self.out_of_order})

    def evidence_end(self):
        return self.stage_steps[len(SLOTS) - 1] if len(self.stage_steps) >= len(SLOTS) else None

    @classmethod
    def memory_values(cls):
        return tuple(range(len(ORDERS)))

    # --- expert -------------------------------------------------------------------------------------
    def _take(self, c, cover):
        """Take a cover by its knob and lift it to the carrying height."""
        pos = self.body_pos(cover)
        yaw = ex.block_yaw(self.body_quat_xyzw(cover)) + GRASP_YAW
        yield from ex.move(c, [pos[0], pos[1], TABLE_TOP_Z + CARRY], yaw)
        yield from ex.move(c, [pos[0], pos[1], pos[2] + KNOB_Z + 0.004], speed=ex.SLOW)
        yield from ex.hold(c, GRASP_SETTLE)
        yield from ex.gripper(c, ex.GRIPPER_CLOSED)
        yield from ex.move(c, [pos[0], pos[1], TABLE_TOP_Z + CARRY], speed=ex.SLOW)

    def _put(self, c, xy, yaw):
        """Carry the held cover over `xy`, turn it to `yaw`, lower it onto the table, release, go back up."""
        rest = TABLE_TOP_Z + COVER_HALF  # down until the rim touches: a cover dropped even 5 mm lands chaotically
        yield from ex.move(c, [xy[0], xy[1], TABLE_TOP_Z + CARRY], yaw + GRASP_YAW)
        yield from ex.move(c, [xy[0], xy[1], rest + KNOB_Z + 0.004], speed=ex.SLOW)
        yield from ex.hold(c, ex.SETTLE)
        yield from ex.gripper(c, ex.GRIPPER_OPEN)
        yield from ex.move(c, [xy[0], xy[1], TABLE_TOP_Z + CARRY], speed=ex.SLOW)

    def expert(self):
        v = self.variant
        c = ex.Cursor(self)
        for i in range(len(SLOTS)):
            block = self.body_pos(f"block{i}")
            yield from self._take(c, f"cover{i}")
            yield from self._put(c, block[:2], ex.block_yaw(self.body_quat_xyzw(f"block{i}")))
        # The decision (which cover hides red) must come after the colours have left the local window at the
        # M(n) input stride (docs/design.md, "Tasks"): wait at the ready pose, over no cover, until they have.
        yield from ex.move(c, READY, 0.0)
        yield from ex.hold(c, max(0, self.min_gap_steps() - (self.step_count - self.stage_steps[len(SLOTS) - 1])))
        self.events.append((self.step_count, "decision"))
        for i in self.uncover_order():
            yield from self._take(c, f"cover{i}")
            yield from self._put(c, np.array(SPOTS[i]) + v["jitter"][1][i], v["yaw"][1][i])
        yield from ex.home(c, self)
