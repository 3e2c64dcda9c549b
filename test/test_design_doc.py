"""docs/design.md: every section the code and docs point to exists."""
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
SEARCHED = ("lyap_monitor", "test", "bench", "docs", "config", "launch", "README.md")


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _files():
    for name in SEARCHED:
        path = ROOT / name
        yield from ([path] if path.is_file() else
                    (p for p in path.rglob("*") if p.suffix in (".py", ".md", ".yaml") and p.is_file()))


def test_every_cited_design_section_exists():
    text = (ROOT / "docs" / "design.md").read_text()
    anchors = {_slug(line[3:]) for line in text.splitlines() if line.startswith("## ")}
    cited = {}
    for path in _files():
        for anchor in re.findall(r"design\.md#([\w\-]+)", path.read_text(errors="replace")):
            cited.setdefault(anchor, path.relative_to(ROOT))
    assert cited, "no references found: the search is broken"
    missing = {a: str(p) for a, p in cited.items() if a not in anchors}
    assert not missing, f"cited sections missing from docs/design.md: {missing}; sections: {sorted(anchors)}"
