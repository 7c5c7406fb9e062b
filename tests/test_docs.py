"""docs/results.md's published tables are the output files' own: the pooled tables rebuild from the kept rollouts
with `dimwam results`, and results.md holds them as docs/tables.py copies them."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"


@pytest.mark.parametrize("name, extra", [("suite", []), ("handover", ["--handover", "decision"])])
def test_pooled_tables_rebuild_from_the_kept_rollouts(cli, tmp_path, name, extra):
    runs = [DOCS / "runs" / f"{name}-s0", DOCS / "runs" / f"{name}-s1"]
    proc = cli("results", *runs, "--by-source", "--pool", *extra, "--out", tmp_path / name)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert (tmp_path / name / "results.md").read_text() == (DOCS / "runs" / name / "results.md").read_text(), (
        f"docs/runs/{name} is not what its runs give: rerun `dimwam results` as docs/results.md says")


def test_results_md_holds_the_output_files_tables():
    spec = importlib.util.spec_from_file_location("docs_tables", DOCS / "tables.py")
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
    doc = (DOCS / "results.md").read_text()
    for name, (source, picks) in tables.BLOCKS.items():
        filled = tables.fill(doc, name, DOCS / source, picks)
        assert filled == doc, f"docs/results.md's '{name}' block differs from docs/{source}: run python docs/tables.py"
    assert "| dimwam | put_back_block | 2 | 100 |" in doc  # the blocks hold tables, not nothing
