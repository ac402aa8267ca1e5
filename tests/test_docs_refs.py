"""The docs stand on their own: every cited section exists and every relative link resolves.

- Each ``SPEC X`` / ``SPEC X.n`` (also lists such as ``SPEC C.1, H.6`` or ``SPEC A.2/H.11``)
  in the code, tests, experiments, benchmarks, README.md and docs/ must name a heading of
  ``docs/spec.md`` (``## A. ...``, ``### A.1 ...``).
- Each ``STYLE n`` / ``STYLE n.m`` (also ``STYLE point n``) must name a heading of
  ``docs/style.md`` (``## 5. ...``).
- Every relative markdown link in README.md and docs/*.md must point to a file or folder of
  the repository, and a ``#fragment`` on a markdown target to one of its headings.
- README.md stays a front page (at most 8,000 bytes) and shows CI's test command verbatim.

The checks are pure functions of text, so the tests below can show that they fail.
"""

from __future__ import annotations

import pathlib
import re
import unicodedata

ROOT = pathlib.Path(__file__).resolve().parents[1]
SPEC_DOC = ROOT / "docs" / "spec.md"
STYLE_DOC = ROOT / "docs" / "style.md"
README = ROOT / "README.md"
README_MAX_BYTES = 8_000
SOURCE_DIRS = ("jaxsafe", "tests", "experiments", "benchmarks", "docs")
SOURCE_SUFFIXES = (".py", ".md")
SELF = pathlib.Path(__file__).resolve()  # holds deliberately bad examples

_SECTION = r"[A-Z](?:\.\d+)?(?![\w])"
_SPEC_RE = re.compile(rf"\bSPEC\s+({_SECTION}(?:\s*(?:,|/|and|or)\s*{_SECTION})*)")
_STYLE_RE = re.compile(r"\bSTYLE\s+(?:point\s+)?(\d+(?:\.\d+)?)(?![.\d])")
_SPEC_HEADING_RE = re.compile(r"^#{1,6}\s+([A-Z](?:\.\d+)?)(?:\.|\s)")
_STYLE_HEADING_RE = re.compile(r"^#{1,6}\s+(\d+(?:\.\d+)?)(?:\.|\s)")
_LINK_RE = re.compile(r"\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_FENCE_RE = re.compile(r"^(```|~~~).*?^\1", re.S | re.M)


def _joined(text: str) -> str:
    """Text with line breaks (and a leading ``#`` of a continued comment) made spaces.

    A reference split over two lines (``SPEC\\n# C.5``) is then found like any other.
    """
    return re.sub(r"[ \t]*\n[ \t]*(?:#+[ \t]*)?", " ", text)


def spec_refs(text: str) -> list[str]:
    """The spec sections a text cites, e.g. ``["C.1", "H.6"]`` for ``SPEC C.1, H.6``."""
    refs = []
    for match in _SPEC_RE.finditer(_joined(text)):
        refs += re.findall(_SECTION, match.group(1))
    return refs


def style_refs(text: str) -> list[str]:
    """The style points a text cites, e.g. ``["18"]`` for ``STYLE 18b/d``."""
    return _STYLE_RE.findall(_joined(text))


def heading_ids(markdown: str, pattern: re.Pattern) -> list[str]:
    """Section numbers of the headings (outside code fences) that ``pattern`` matches."""
    body = _FENCE_RE.sub("", markdown)
    return [m.group(1) for line in body.splitlines() if (m := pattern.match(line))]


def unresolved(texts: dict[str, str], refs_of, ids: set[str]) -> list[str]:
    """``"path: REF"`` for every reference of ``texts`` (path -> text) not in ``ids``."""
    return [
        f"{path}: {ref}"
        for path, text in sorted(texts.items())
        for ref in refs_of(text)
        if ref not in ids
    ]


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, spaces -> '-'."""
    text = heading.strip().lower()
    kept = "".join(ch for ch in text if ch in " -_" or unicodedata.category(ch)[0] in "LN")
    return kept.replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    """All heading anchors of a markdown text (repeated headings get ``-1``, ``-2``...)."""
    seen: dict[str, int] = {}
    result = set()
    for line in _FENCE_RE.sub("", markdown).splitlines():
        m = re.match(r"^#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        slug = github_slug(m.group(1))
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        result.add(slug if count == 0 else f"{slug}-{count}")
    return result


def broken_links(path: pathlib.Path, text: str, root: pathlib.Path) -> list[str]:
    """``"file: target (why)"`` for relative links and images of ``text`` (in ``path``) that miss."""
    problems = []
    root = root.resolve()
    for target in _LINK_RE.findall(_FENCE_RE.sub("", text)):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto: ...
            continue
        file_part, _, fragment = target.partition("#")
        resolved = (path.parent / file_part).resolve() if file_part else path.resolve()
        rel = path.resolve().relative_to(root)
        if root not in resolved.parents and resolved != root:
            problems.append(f"{rel}: {target} (outside the repository)")
        elif not resolved.exists():
            problems.append(f"{rel}: {target} (no such file)")
        elif fragment and resolved.suffix == ".md":
            if fragment not in anchors(resolved.read_text(encoding="utf-8")):
                problems.append(f"{rel}: {target} (no heading with anchor #{fragment})")
    return problems


def _sources() -> dict[str, str]:
    files = [README] + [
        p
        for d in SOURCE_DIRS
        for p in sorted((ROOT / d).rglob("*"))
        if p.suffix in SOURCE_SUFFIXES
        and p.is_file()
        and p.resolve() != SELF
        and "__pycache__" not in p.parts
    ]
    return {str(p.relative_to(ROOT)): p.read_text(encoding="utf-8") for p in files}


def _markdown_docs() -> list[pathlib.Path]:
    return [README] + sorted((ROOT / "docs").glob("*.md"))


def test_every_spec_reference_has_a_heading():
    ids = heading_ids(SPEC_DOC.read_text(encoding="utf-8"), _SPEC_HEADING_RE)
    missing = unresolved(_sources(), spec_refs, set(ids))
    assert not missing, "SPEC references without a heading in docs/spec.md:\n" + "\n".join(missing)


def test_every_style_reference_has_a_heading():
    ids = heading_ids(STYLE_DOC.read_text(encoding="utf-8"), _STYLE_HEADING_RE)
    missing = unresolved(_sources(), style_refs, set(ids))
    assert not missing, "STYLE references without a heading in docs/style.md:\n" + "\n".join(
        missing
    )


def test_section_headings_are_unique():
    for doc, pattern in ((SPEC_DOC, _SPEC_HEADING_RE), (STYLE_DOC, _STYLE_HEADING_RE)):
        ids = heading_ids(doc.read_text(encoding="utf-8"), pattern)
        repeated = sorted({i for i in ids if ids.count(i) > 1})
        assert not repeated, f"{doc.relative_to(ROOT)}: repeated section numbers {repeated}"


def test_relative_links_resolve():
    problems = []
    for path in _markdown_docs():
        problems += broken_links(path, path.read_text(encoding="utf-8"), ROOT)
    assert not problems, "broken relative links:\n" + "\n".join(problems)


def test_readme_is_a_front_page():
    size = len(README.read_bytes())
    assert size <= README_MAX_BYTES, f"README.md is {size} bytes; at most {README_MAX_BYTES}"
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    test_command = next(line for line in ci.splitlines() if "-m pytest" in line)
    assert test_command.strip() in README.read_text(encoding="utf-8"), (
        f"README.md must show CI's test command verbatim: {test_command.strip()!r}"
    )


def test_the_checks_catch_what_they_should(tmp_path):
    """A bad reference or link is reported with its file; the formats are all parsed."""
    spec = "## A. Envs\n### A.1 Setup\n```\n### Z.9 inside a fence\n```\n## H. Traps\n### H.5 Bug\n"
    ids = set(heading_ids(spec, _SPEC_HEADING_RE))
    assert ids == {"A", "A.1", "H", "H.5"}
    texts = {
        "ok.py": "SPEC A.1/H.5, and SPEC A; SPEC A.1, 50 steps; not a SPEC: ref",
        "split.py": "# see SPEC\n# H.5 here",
        "bad.py": "SPEC A.2, H.5 and SPEC Z.9",
    }
    assert spec_refs(texts["ok.py"]) == ["A.1", "H.5", "A", "A.1"]
    assert spec_refs(texts["split.py"]) == ["H.5"]
    assert unresolved(texts, spec_refs, ids) == ["bad.py: A.2", "bad.py: Z.9"]

    style_ids = set(heading_ids("## 4. Seeds\n## 18. Tests\n", _STYLE_HEADING_RE))
    style_texts = {"a.py": "STYLE 18b/d and STYLE point 4", "b.py": "(STYLE 4.4)"}
    assert unresolved(style_texts, style_refs, style_ids) == ["b.py: 4.4"]

    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "spec.md").write_text("# Spec\n## A. Envs\n", encoding="utf-8")
    readme = tmp_path / "README.md"
    text = (
        "[ok](docs/spec.md) [anchor](docs/spec.md#a-envs) [web](https://example.org/x.md) "
        "[gone](docs/missing.md) [bad anchor](docs/spec.md#b-nothing) [up](../elsewhere.md)"
    )
    assert broken_links(readme, text, tmp_path) == [
        "README.md: docs/missing.md (no such file)",
        "README.md: docs/spec.md#b-nothing (no heading with anchor #b-nothing)",
        "README.md: ../elsewhere.md (outside the repository)",
    ]
    assert github_slug("C.3 Cost critic and the cost modes") == "c3-cost-critic-and-the-cost-modes"
