"""The memory-task suite (docs/design.md, "Tasks").

`TASKS` maps each task name to its env class; `make_task` builds one.
"""
from __future__ import annotations

import difflib

from pipeline.errors import DimwamError


def _registry():
    from pipeline.tasks.battery_try import BatteryTry
    from pipeline.tasks.blocks_ranking_try import BlocksRankingTry
    from pipeline.tasks.cover_blocks import CoverBlocks
    from pipeline.tasks.find_blue_block import FindBlueBlock
    from pipeline.tasks.line_swap import LineSwap
    from pipeline.tasks.observe_and_pick_up import ObserveAndPickUp
    from pipeline.tasks.press_button import PressButton
    from pipeline.tasks.press_twice import PressTwice
    from pipeline.tasks.put_back_block import PutBackBlock
    from pipeline.tasks.rearrange_blocks import RearrangeBlocks
    from pipeline.tasks.swap_blocks import SwapBlocks
    from pipeline.tasks.swap_T import SwapT
    from pipeline.tasks.triangle_swap import TriangleSwap

    return {cls.name: cls for cls in (PutBackBlock, SwapBlocks, RearrangeBlocks, ObserveAndPickUp, PressButton,
                                      SwapT, CoverBlocks, BatteryTry,
                                      BlocksRankingTry, FindBlueBlock, LineSwap, TriangleSwap,
                                      PressTwice)}


TASK_NAMES = ("put_back_block", "swap_blocks", "rearrange_blocks", "observe_and_pick_up", "press_button",
              "swap_T", "cover_blocks", "battery_try", "blocks_ranking_try", "find_blue_block",
              "line_swap", "triangle_swap", "press_twice")


def resolve_tasks(names) -> list[str]:
    """Expand `all`, check every name (one-line error listing the valid ones)."""
    out = []
    for n in names:
        if n == "all":
            out += [t for t in TASK_NAMES if t not in out]
            continue
        if n not in TASK_NAMES:
            close = difflib.get_close_matches(n, TASK_NAMES, n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise DimwamError(f"unknown task {n!r}{hint}; valid tasks: {', '.join(TASK_NAMES)}, all")
        if n not in out:
            out.append(n)
    return out


def task_class(name: str):
    resolve_tasks([name])
    return _registry()[name]


def make_task(name: str, config=None, seed: int = 0):
    env = task_class(name)(config=config, seed=seed)
    return env
