"""Every relative link in README.md and docs/ leads somewhere: the file (or folder) exists and, for a
`#anchor` into a Markdown file, that file has a heading with that anchor under GitHub's slug rules.
A moved section or a renamed file breaks links silently on GitHub; here it fails with the line."""
from __future__ import annotations

import re
import unicodedata
from pathlib import Path
from urllib.parse import unquote

ROOT = Path(__file__).resolve().parents[1]
FENCE = re.compile(r"^\s*(```|~~~)")
CODE_SPAN = re.compile(r"(`+).+?\1")
# [text](target) and ![alt](target), the target optionally in <...> and followed by a "title"
LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
EXTERNAL = re.compile(r"^[a-z][a-z0-9+.-]*:", re.I)  # http:, https:, mailto:, ...


def documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def prose_lines(text: str) -> list[tuple[int, str]]:
    """The lines outside fenced code blocks, numbered from 1."""
    out, fenced = [], False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            out.append((number, line))
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: the rendered text lowercased, every character that is not a letter,
    mark, number, `_`, `-` or space dropped, spaces turned into `-`."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)  # a link in a heading anchors on its text
    text = re.sub(r"<[^>]+>", "", text).lower()
    kept = "".join(c for c in text if c in " -_" or unicodedata.category(c)[0] in "LMN")
    return kept.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading's anchor in a Markdown file; a repeated heading gets -1, -2, ... as GitHub numbers it."""
    found, counts = set(), {}
    for _, line in prose_lines(path.read_text(encoding="utf-8")):
        m = HEADING.match(line)
        if m:
            base = slug(m.group(2))
            n = counts.get(base, 0)
            counts[base] = n + 1
            found.add(f"{base}-{n}" if n else base)
    return found


def resolve(doc: Path, target: str) -> Path:
    """Where a link points: from the linking file's folder."""
    return doc.parent / unquote(target)


def broken_links(docs: list[Path], root: Path = ROOT) -> list[str]:
    """One line per link that leads nowhere: `file:line: target: why`."""
    problems, cache = [], {}
    for doc in docs:
        for number, line in prose_lines(doc.read_text(encoding="utf-8")):
            for target in LINK.findall(CODE_SPAN.sub("", line)):  # a link shown as code is no link
                if EXTERNAL.match(target):
                    continue
                path_part, _, anchor = target.partition("#")
                dest = resolve(doc, path_part) if path_part else doc
                where = f"{doc.relative_to(root)}:{number}: {target}"
                if path_part.startswith("/"):  # GitHub reads it from the repository; a clone's viewer, from /
                    problems.append(f"{where}: starts at / (write it relative to {doc.relative_to(root)})")
                elif not dest.exists():
                    problems.append(f"{where}: no such file")
                elif anchor and dest.suffix == ".md":
                    if dest not in cache:
                        cache[dest] = anchors(dest)
                    if unquote(anchor).lower() not in cache[dest]:
                        problems.append(f"{where}: no heading with this anchor in {dest.relative_to(root)}")
    return problems


def test_every_relative_link_in_the_docs_resolves():
    problems = broken_links(documents())
    assert not problems, "broken links:\n" + "\n".join(problems)


def test_the_checker_reports_a_missing_file_a_missing_anchor_and_passes_good_links(tmp_path):
    """The check itself can fail: a fabricated page with good and bad links, headings that need GitHub's
    slug rules (code, punctuation, ×, a repeated heading), and links inside code that are not links."""
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "other.md").write_text(
        "# Other\n\n## Many rovers: `large16` (64×64)\n\n### What ran\n\n### What ran\n\n```\n# not a heading\n```\n")
    (tmp_path / "pic.png").write_bytes(b"")
    page = tmp_path / "README.md"
    page.write_text("\n".join([
        "[ok](docs/other.md#many-rovers-large16-6464) ![pic](pic.png) [again](docs/other.md#what-ran-1)",
        "[root](/docs/other.md) [here](#top) [web](https://example.com/x.md#nowhere)",
        "[gone](docs/missing.md) ![gone](docs/missing.png)",
        "[bad anchor](docs/other.md#many-rovers-large16-64x64) [third](docs/other.md#what-ran-2)",
        "[fenced](docs/other.md#not-a-heading) `[code](nowhere.md)`",
        "```", "[in a block](nowhere.md)", "```", "# Top"]))
    problems = broken_links([page], root=tmp_path)
    assert [p.split(": ", 1)[0] + ": " + p.split(": ")[1] for p in problems] == [
        "README.md:2: /docs/other.md", "README.md:3: docs/missing.md", "README.md:3: docs/missing.png",
        "README.md:4: docs/other.md#many-rovers-large16-64x64", "README.md:4: docs/other.md#what-ran-2",
        "README.md:5: docs/other.md#not-a-heading"], problems


def test_the_report_rebases_a_notes_files_links_to_where_it_copies_them(tmp_path):
    """A notes file links from its own folder; `lunarfleet report` copies it into docs/results.md, one or
    two folders up, so each link must be rewritten to resolve from there too."""
    from experiments.report import notes_of

    d = tmp_path / "docs" / "results"
    (d / "large").mkdir(parents=True)
    (d / "large" / "notes.md").write_text(
        "[world](../../world.md#rules) [json](../../../benchmarks/x.json) [web](https://example.com/a.md) [here](#top)")
    (text, blank) = notes_of(d / "large", d)
    assert blank == "" and text == ("[world](world.md#rules) [json](../benchmarks/x.json) "
                                    "[web](https://example.com/a.md) [here](#top)")
    assert notes_of(d, d) == []
