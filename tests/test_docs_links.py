"""The documentation stands on its own: its links resolve inside the repository, and nothing
refers to a design file that lives outside it (docs/architecture.md holds what the code relies on).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

# [text](target) and [text](target "title"); images too. Reference-style links are not used here.
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_FENCE = re.compile(r"^\s*(```|~~~)")
_EXTERNAL = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")  # http:, https:, mailto: ...
# what may never be cited as documentation: it is not in the repository
_OUTSIDE_DOC = re.compile(r"(?i:design\.md)|\bDESIGN notes\b")


def _prose_lines(path: Path):
    """(line number, text) outside fenced code blocks, where a link is a link."""
    fenced = False
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield number, re.sub(r"`[^`]*`", "", line)  # inline code is not a link either


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, line in _prose_lines(path):
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m:
            slug = _slug(m.group(1))
            n = seen.get(slug, 0)
            seen[slug] = n + 1
            out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def _links(path: Path):
    for number, line in _prose_lines(path):
        for m in _LINK.finditer(line):
            yield number, m.group(1)


def test_every_doc_is_found():
    names = {p.name for p in DOCS}
    assert {"README.md", "architecture.md", "CONTRACTS.md", "lab-notebook.md"} <= names


def _broken_links(doc: Path, root: Path = ROOT) -> list[str]:
    bad = []
    for number, target in _links(doc):
        if _EXTERNAL.match(target):
            continue
        file_part, _, anchor = target.partition("#")
        dest = (doc.parent / file_part).resolve() if file_part else doc
        where = f"{doc.relative_to(root)}:{number}: {target}"
        if not dest.is_relative_to(root):
            bad.append(f"{where} (outside the repository)")
        elif not dest.exists():
            bad.append(f"{where} (no such file)")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{where} (no heading #{anchor} in {dest.name})")
    return bad


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve_inside_the_repository(doc):
    bad = _broken_links(doc)
    assert not bad, "broken links:\n" + "\n".join(bad)


def _text_files():
    yield ROOT / "README.md"
    for top in ("colloc", "native", "docs"):
        for path in sorted((ROOT / top).rglob("*")):
            if path.is_file() and "__pycache__" not in path.parts \
                    and path.suffix not in (".so", ".o", ".a", ".pyc", ".png", ".npz"):
                yield path


def test_nothing_cites_a_design_file_outside_the_repository():
    hits = []
    for path in _text_files():
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue  # a binary build product
        for number, line in enumerate(text.splitlines(), 1):
            if _OUTSIDE_DOC.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{number}: {line.strip()}")
    assert not hits, "cite docs/architecture.md instead:\n" + "\n".join(hits)


def test_the_link_checker_sees_a_broken_link(tmp_path):
    # the checker itself: a missing file, an escape from the repository, a bad anchor; links in
    # code are not links
    repo = tmp_path / "repo"
    (repo / "docs").mkdir(parents=True)
    (repo / "docs" / "other.md").write_text("# Other part\n", encoding="utf-8")
    doc = repo / "docs" / "x.md"
    doc.write_text("# Top\n[a](missing.md) [b](../../outside.md) [c](#top) [d](#nowhere)\n"
                   "[e](other.md#other-part) [f](https://example.org/x.md) `[g](nope.md)`\n"
                   "```\n[in code](ignored.md)\n```\n", encoding="utf-8")
    (tmp_path / "outside.md").write_text("# Outside\n", encoding="utf-8")
    bad = _broken_links(doc, repo)
    assert [b.split(": ", 1)[1] for b in bad] == [
        "missing.md (no such file)", "../../outside.md (outside the repository)",
        "#nowhere (no heading #nowhere in x.md)"]
