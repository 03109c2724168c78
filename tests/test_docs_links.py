"""The documentation's links: every relative link in README.md, CHANGELOG.md, docs/**/*.md and the
results READMEs names a file or directory of the repository (never one outside it), and every
``#anchor`` (same file or another Markdown file) matches a heading's GitHub slug or an explicit
``<a id="...">``.  External links (``https://...``) are not followed.

GitHub's slug of a heading: its text without Markdown (code spans, emphasis, links), lowercased,
every punctuation or symbol character dropped except ``-`` and ``_``, every space a ``-``; a
repeated slug gets ``-1``, ``-2``, ... in order.  The checker's own tests below make it fail on a
broken file, a broken anchor and a link out of the repository.
"""

from __future__ import annotations

import re
import unicodedata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

FENCE = re.compile(r"^\s*(```|~~~)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
CODE_SPAN = re.compile(r"(`+)(.+?)\1")
INLINE_LINK = re.compile(r"!?\[((?:[^\[\]]|\[[^\]]*\])*)\]\(\s*<?([^)\s>]*)>?(?:\s+[\"'][^)]*[\"'])?\s*\)")
REF_DEF = re.compile(r"^ {0,3}\[[^\]]+\]:\s*<?(\S+?)>?(?:\s+.*)?$")
HTML_ANCHOR = re.compile(r"<a\s+(?:id|name)=\"([^\"]+)\"", re.IGNORECASE)


def doc_files(root: Path = ROOT) -> list[Path]:
    """The Markdown files whose links are checked."""
    files = [root / "README.md", root / "CHANGELOG.md"]
    files += sorted((root / "docs").rglob("*.md"))
    files += sorted((root / "results").glob("README.md")) + sorted((root / "results").glob("*/README.md"))
    return [f for f in files if f.is_file()]


def strip_markup(text: str) -> str:
    """Heading text as GitHub renders it: links to their text, code spans to their content, no
    emphasis markers or HTML tags."""
    text = INLINE_LINK.sub(lambda m: m.group(1), text)
    text = CODE_SPAN.sub(lambda m: m.group(2), text)
    text = re.sub(r"<[^>]+>", "", text)
    return text.replace("*", "").replace("~~", "")


def slug(heading: str) -> str:
    """GitHub's anchor of a heading's text (without the ``-N`` of a repeated one)."""
    out = []
    for ch in strip_markup(heading).strip().lower():
        if ch in "-_" or ch == " ":
            out.append("-" if ch == " " else ch)
        elif unicodedata.category(ch)[0] in "PS":
            continue
        else:
            out.append(ch)
    return "".join(out)


def _lines_outside_fences(text: str):
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield n, line


def anchors(text: str) -> set[str]:
    """Every anchor a Markdown text defines: heading slugs (repeats numbered) and ``<a id=...>``."""
    seen: dict[str, int] = {}
    out = set()
    for _, line in _lines_outside_fences(text):
        out.update(HTML_ANCHOR.findall(line))
        m = HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        k = seen.get(base, 0)
        seen[base] = k + 1
        out.add(base if k == 0 else f"{base}-{k}")
    return out


def links(text: str) -> list[tuple[int, str]]:
    """(line, target) of every inline link, image and reference definition outside code."""
    out = []
    for n, line in _lines_outside_fences(text):
        m = REF_DEF.match(line)
        if m:
            out.append((n, m.group(1)))
            continue
        bare = CODE_SPAN.sub("", line)
        out += [(n, m.group(2)) for m in INLINE_LINK.finditer(bare)]
    return out


def broken_links(path: Path, root: Path = ROOT) -> list[str]:
    """One message per link of ``path`` that does not resolve inside ``root``."""
    problems = []
    text = path.read_text()
    cache: dict[Path, set[str]] = {path.resolve(): anchors(text)}
    for n, target in links(text):
        if not target or re.match(r"^[a-z][a-z0-9+.-]*:", target, re.IGNORECASE):
            continue  # external (https:, mailto:, ...) or empty
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path.resolve()
        where = f"{path.relative_to(root)}:{n}: {target}"
        if not dest.is_relative_to(root.resolve()):
            problems.append(f"{where}: points outside the repository")
            continue
        if not dest.exists():
            problems.append(f"{where}: no such file")
            continue
        if anchor and dest.suffix == ".md":
            if dest not in cache:
                cache[dest] = anchors(dest.read_text())
            if anchor not in cache[dest]:
                rel = dest.relative_to(root.resolve())
                problems.append(f"{where}: no heading with anchor #{anchor} in {rel}")
    return problems


# ----------------------------------------------------------------------------- the checker itself
@pytest.mark.parametrize(
    "heading, expected",
    [
        ("Quick start", "quick-start"),
        ("Train → load → evaluate → replay", "train--load--evaluate--replay"),
        ("The neural-map read (`Config.map_read`, Eq. 20–22)", "the-neural-map-read-configmap_read-eq-2022"),
        ("The seed runner (`shwm_jax.run.runner.SeedRunner`)", "the-seed-runner-shwm_jaxrunrunnerseedrunner"),
        ("A seed's number depends on **how many** seeds", "a-seeds-number-depends-on-how-many-seeds"),
        ("[Link](x.md) and `code`", "link-and-code"),
        ("§3 The agent: η and ε", "3-the-agent-η-and-ε"),
    ],
)
def test_slug_follows_github(heading, expected):
    assert slug(heading) == expected


def test_repeated_headings_get_numbered_anchors():
    text = '# Notes\n\n## Notes\n\n```\n# not a heading\n```\n\n### Notes\n<a id="custom"></a>text\n'
    assert anchors(text) == {"notes", "notes-1", "notes-2", "custom"}


def test_checker_finds_broken_files_anchors_and_links_out_of_the_repository(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "other.md").write_text("# Other page\n\n## A section\n")
    page = tmp_path / "docs" / "page.md"
    page.write_text(
        "# Page\n\n"
        "[ok](other.md#a-section) [ok too](#page) [dir](.) [web](https://example.org/x.md#y)\n"
        "`[in code](missing.md)`\n\n"
        "[gone](missing.md) [bad anchor](other.md#no-such-section) [same file](#nowhere)\n"
        "[outside](../../elsewhere/file.md)\n\n"
        "[ref]: other.md#a-section\n"
    )
    problems = broken_links(page, tmp_path)
    assert len(problems) == 4, problems
    assert "missing.md: no such file" in problems[0]
    assert "#no-such-section" in problems[1] and "#nowhere" in problems[2]
    assert "outside the repository" in problems[3]


# ----------------------------------------------------------------------------- the repository's docs
def test_the_checked_files_include_the_front_door_and_every_doc():
    names = {f.relative_to(ROOT).as_posix() for f in doc_files()}
    assert "README.md" in names and "docs/design.md" in names and "docs/experiments/README.md" in names


@pytest.mark.parametrize("path", doc_files(), ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(path):
    assert broken_links(path) == []
