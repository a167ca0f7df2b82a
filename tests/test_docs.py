"""The README is a user guide and docs/ holds the rest: every relative link resolves, the guide stays short."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 300
README_MAX_WIDTH = 120

_LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")  # [text](target), not an image
_FENCE = re.compile(r"^(```|~~~)")


def _prose(text: str) -> str:
    """The text outside fenced code blocks (a link-like string in code is not a link)."""
    out, fenced = [], False
    for line in text.splitlines():
        if _FENCE.match(line.strip()):
            fenced = not fenced
            continue
        if not fenced:
            out.append(line)
    return "\n".join(out)


def _anchors(text: str) -> set[str]:
    """GitHub's anchors of a page's headings: lowercased, punctuation dropped, spaces as hyphens, repeats
    numbered."""
    seen: dict[str, int] = {}
    out = set()
    for line in _prose(text).splitlines():
        m = re.match(r"#{1,6}\s+(.*)", line)
        if not m:
            continue
        slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def test_there_are_docs_pages():
    names = {p.name for p in PAGES}
    assert {"architecture.md", "wire.md", "deploy.md", "benchmarks.md", "science.md"} <= names


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_points_to_an_existing_file(page: Path):
    text = page.read_text(encoding="utf-8")
    links = _LINK.findall(_prose(text))
    assert links or page.name != "README.md"  # the README links to the docs
    for target in links:
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:, ...
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.exists(), f"{page.name}: link to {target!r}: {dest} does not exist"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest.read_text(encoding="utf-8")), \
                f"{page.name}: link to {target!r}: {dest.name} has no heading #{anchor}"


def test_the_readme_is_a_short_guide():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = text.splitlines()
    assert len(lines) <= README_MAX_LINES, f"README.md has {len(lines)} lines (at most {README_MAX_LINES})"
    wide = [i + 1 for i, line in enumerate(lines) if len(line) > README_MAX_WIDTH]
    assert not wide, f"README.md lines over {README_MAX_WIDTH} characters: {wide}"
    for needle in ("make up", "make test", "docs/architecture.md", "docs/wire.md", "docs/deploy.md",
                   "docs/benchmarks.md", "docs/science.md"):
        assert needle in text, needle


def test_the_anchor_rule():
    text = "# A: b (`c`)\n## A: b (`c`)\n```\n# not a heading\n```\n### Under_score & more\n"
    assert _anchors(text) == {"a-b-c", "a-b-c-1", "under_score--more"}


def test_no_merge_conflict_is_left_in_a_tracked_file():
    import subprocess

    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True).stdout.split()
    marker = re.compile(r"^(<{7} |>{7} |={7}$)", re.M)
    left = [f for f in files if (ROOT / f).is_file() and not (ROOT / f).is_symlink()
            and marker.search((ROOT / f).read_text(errors="replace"))]
    assert not left, left
