"""Copy tables from `dimwam results` output files into docs/results.md, between its `<!-- NAME -->` and
`<!-- /NAME -->` markers, so that the tables a reader sees are the output files' own (run after `dimwam results`):

    python docs/tables.py            # rewrites docs/results.md in place; prints the blocks it filled
"""
import re
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
# marker name -> (results.md made by `dimwam results`, [(section heading starts with, index of the table in it)])
BLOCKS = {
    "pooled suite": ("runs/suite/results.md", [("Pooled over runs", 0), ("Pooled over runs", 1),
                                               ("Full-task success rate", 0)]),
    "pooled handover": ("runs/handover/results.md", [("Pooled over runs", 0)]),
}


def tables(md: str, heading: str) -> list[str]:
    """The tables (runs of `|` lines) of the first `## heading...` section of md."""
    sections = re.split(r"^## ", md, flags=re.M)
    section = next((s for s in sections if s.startswith(heading)), None)
    if section is None:
        sys.exit(f"docs/tables.py: no section '## {heading}...' in the results file; rerun `dimwam results`")
    return ["\n".join(m.group(0).splitlines()) for m in re.finditer(r"(^\|.*\n?)+", section, flags=re.M)]


def fill(doc: str, name: str, source: Path, picks: list[tuple[str, int]]) -> str:
    md = source.read_text()
    body = "\n\n".join(tables(md, heading)[i] for heading, i in picks)
    pattern = re.compile(rf"(<!-- {re.escape(name)} -->\n).*?(\n<!-- /{re.escape(name)} -->)", re.S)
    if not pattern.search(doc):
        sys.exit(f"docs/tables.py: docs/results.md has no '<!-- {name} -->' ... '<!-- /{name} -->' block")
    return pattern.sub(lambda m: f"{m.group(1)}\n{body}\n{m.group(2)}", doc)


def main() -> None:
    path = DOCS / "results.md"
    doc = path.read_text()
    for name, (source, picks) in BLOCKS.items():
        doc = fill(doc, name, DOCS / source, picks)
        print(f"{name}: {len(picks)} table(s) from docs/{source}")
    path.write_text(doc)


if __name__ == "__main__":
    main()
