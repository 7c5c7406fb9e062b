"""Temporary forwarder, not a benchmark: this diagnostic moved to diagnostics/offline_actions.py (issue 24).

It is here only because ladder runs started before the move (data/ladder_snap.sh, a copy of docs/ladder.sh)
still call `python bench/offline_actions.py`; delete it once those runs have finished. Use
`python diagnostics/offline_actions.py` (same arguments).
"""
import runpy
from pathlib import Path

if __name__ == "__main__":
    runpy.run_path(str(Path(__file__).resolve().parents[1] / "diagnostics" / "offline_actions.py"), run_name="__main__")
