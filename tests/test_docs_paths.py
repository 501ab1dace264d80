"""No absolute machine path in the README or any doc: a reader's machine has none of ours.

Data a documented command needs lives under a relative folder (``data/heldout``, ``report/``) made by
a command shown beside it, so ``/work/...``, ``/tmp/...`` or ``/home/...`` in a doc is a command
that runs only on the machine it was measured on.
"""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted(ROOT.glob("CHANGELOG.md"))]
# A path that starts at the root of a machine's file system, after the start of a line, a space,
# a quote, a backtick, a parenthesis or an equals sign (so ``docs/data/x`` or a URL does not count).
ABSOLUTE = re.compile(r"(^|[ `'\"(=])(/(?:work|tmp|home|root|mnt|opt|data|srv|var|scratch|Users)/\S*)")


def absolute_paths(text: str) -> list[tuple[int, str]]:
    """(1-based line, path) of every absolute machine path in ``text``."""
    return [(number, match.group(2)) for number, line in enumerate(text.splitlines(), 1)
            for match in ABSOLUTE.finditer(line)]


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_absolute_machine_path(doc: Path):
    found = absolute_paths(doc.read_text())
    where = doc.relative_to(ROOT).as_posix()
    assert not found, "absolute machine paths (use a relative folder made by a command shown beside it):\n" + \
        "\n".join(f"{where}:{line}: {path}" for line, path in found)


def test_the_docs_are_read():
    names = {p.relative_to(ROOT).as_posix() for p in DOCUMENTS}
    assert {"README.md", "docs/benchmarks.md", "docs/results.md", "docs/usage.md"} <= names


def test_the_pattern_finds_what_it_should():
    text = ("run `coff eval --data /work/data/heldout`\n"
            "/tmp/rx_data holds it\n"
            "(see /home/me/x) and --out=/mnt/disk/y\n"
            "relative data/heldout, docs/data/x.md, https://example.org/work/x and report/tmp/z are fine\n")
    assert absolute_paths(text) == [(1, "/work/data/heldout`"), (2, "/tmp/rx_data"), (3, "/home/me/x)"),
                                    (3, "/mnt/disk/y")]


# A heading says what its section measures; an issue number is the history of a change, not a title.
ISSUE_IN_HEADING = re.compile(r"^#{1,6} .*(#\d+|\bissue\b)", re.IGNORECASE)


def issue_headings(text: str) -> list[tuple[int, str]]:
    """(1-based line, heading) of every markdown heading that names an issue (fenced code is skipped)."""
    found, fenced = [], False
    for number, line in enumerate(text.splitlines(), 1):
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and ISSUE_IN_HEADING.match(line):
            found.append((number, line))
    return found


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_no_heading_names_an_issue(doc: Path):
    found = issue_headings(doc.read_text())
    assert not found, "\n".join(f"{doc.relative_to(ROOT).as_posix()}:{n}: {h}" for n, h in found)


def test_the_heading_rule_finds_what_it_should():
    text = "## Receiver (issue #27)\n```bash\n# issue #3 in a shell comment\n```\n### Step 2 of #12\n## Speed, see #27 in the text\n"
    assert issue_headings(text) == [(1, "## Receiver (issue #27)"), (5, "### Step 2 of #12"),
                                    (6, "## Speed, see #27 in the text")]


# A section another document sends the reader to: docs/x.md, "Heading" or docs/x.md ("Heading").
SECTION_REFERENCE = re.compile(r"((?:docs/)?[\w.-]+\.md)(?:,|\s*\()\s*\"([^\"]{3,80})\"")


def _plain(text: str) -> str:
    return " ".join(text.replace("`", "").split()).lower()


def broken_section_references(text: str) -> list[tuple[str, str]]:
    """(document, section) of every quoted section reference whose document has no such heading."""
    broken = []
    for match in SECTION_REFERENCE.finditer(text):
        name, section = match.group(1), match.group(2)
        target = ROOT / name if "/" in name or (ROOT / name).is_file() else ROOT / "docs" / name
        headings = [_plain(line.lstrip("#")) for line in target.read_text().splitlines() if line.startswith("#")] \
            if target.is_file() else []
        if not any(_plain(section) in heading for heading in headings):
            broken.append((name, section))
    return broken


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_section_a_doc_sends_the_reader_to_exists(doc: Path):
    broken = broken_section_references(doc.read_text())
    assert not broken, f"{doc.relative_to(ROOT).as_posix()} names sections that are not there: {broken}"


def test_the_section_rule_finds_what_it_should():
    assert broken_section_references('see docs/training.md, "The sender-cell levers"') == []
    assert broken_section_references('docs/benchmarks.md ("Where a sender\'s\ncells are lost")') == []
    assert broken_section_references('docs/training.md, "No such section"') == [("docs/training.md", "No such section")]
    assert broken_section_references('docs/nothing.md, "Anything"') == [("docs/nothing.md", "Anything")]
