"""The documentation holds together: every relative link in README.md, BENCHMARKS.md, docs/**/*.md and
services/shelf/PROTOCOL.md points at a file of the repository, every `#anchor` names a heading of its
target (GitHub's slugs), the README stays a README (at most 300 lines), and no line runs past 200
characters (a generated table's rows aside: a markdown table row cannot wrap).

`broken_links(root, files)` is the checker; the last tests break links on purpose in tmp_path to show
that it catches them.
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README_MAX_LINES = 300
LINE_MAX = 200
# Known long lines still to wrap, per page: the count must match exactly (it may only go down, and
# the entry goes once it is 0). docs/benchmarks-history.md: two table rows of the lab notebook.
LONG_LINES_PENDING = {"docs/benchmarks-history.md": 2}

LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]*)>?(?:\s+\"[^\"]*\")?\s*\)")
HEADING = re.compile(r"^ {0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
FENCE = re.compile(r"^ {0,3}(```|~~~)")
CODE_SPAN = re.compile(r"(`+)(.+?)\1")
HTML_ANCHOR = re.compile(r"<a\s+(?:name|id)=\"([^\"]+)\"", re.I)
SECTION = re.compile(r"<!-- (/?)SECTION:([\w-]+)( \(generated[^)]*\))? -->")
EXTERNAL = re.compile(r"^[a-z][a-z0-9+.-]*:", re.I)   # https:, mailto:, ...


def doc_files(root: Path = ROOT, protocol: bool = True) -> list[Path]:
    """README.md, BENCHMARKS.md and docs/**/*.md, and (for the links) services/shelf/PROTOCOL.md."""
    files = [root / "README.md", root / "BENCHMARKS.md", *sorted((root / "docs").rglob("*.md"))]
    files = [f for f in files if f.exists()]
    extra = root / "services" / "shelf" / "PROTOCOL.md"
    return files + ([extra] if protocol and extra.exists() else [])


def prose_lines(text: str):
    """(line number, line) outside fenced code blocks, inline code spans blanked out."""
    fence = None
    for n, line in enumerate(text.split("\n"), 1):
        m = FENCE.match(line)
        if m:
            fence = None if fence == m.group(1) else (fence or m.group(1))
            continue
        if fence is None:
            yield n, CODE_SPAN.sub(lambda c: " " * len(c.group(0)), line)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: its text (links as their text, code without backticks),
    lower-cased, punctuation dropped (but - and _), each space a hyphen."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = re.sub(r"<[^>]+>", "", text).lower()
    text = "".join(c for c in text if c.isalnum() or c in "-_ ")
    return text.replace(" ", "-")


def anchors(text: str) -> set[str]:
    """Every anchor a markdown page offers: its headings' slugs (a repeated one gets -1, -2, ...)
    and explicit <a name=...> / id=... anchors."""
    seen: dict[str, int] = {}
    out = set()
    fence = None
    for line in text.split("\n"):
        m = FENCE.match(line)
        if m:
            fence = None if fence == m.group(1) else (fence or m.group(1))
            continue
        if fence is not None:
            continue
        out.update(HTML_ANCHOR.findall(line))
        h = HEADING.match(line)
        if h:
            base = slug(h.group(2))
            k = seen.get(base, 0)
            seen[base] = k + 1
            out.add(base if k == 0 else f"{base}-{k}")
    return out


def git_ignored(root: Path, paths: list[Path]) -> set[Path]:
    """The paths git ignores (a link to one works here but not in a fresh clone); none without git."""
    if not paths or not (root / ".git").exists():
        return set()
    try:
        r = subprocess.run(["git", "check-ignore", "--stdin"], cwd=root, capture_output=True, text=True,
                           input="\n".join(str(p.relative_to(root)) for p in paths), timeout=30)
    except (OSError, subprocess.SubprocessError):
        return set()
    return {(root / line).resolve() for line in r.stdout.splitlines() if line}


def broken_links(root: Path, files: list[Path]) -> list[str]:
    """`file:line: [link] reason` for every relative link whose file or anchor is missing."""
    root = root.resolve()
    problems, targets = [], []
    page_anchors: dict[Path, set[str]] = {}

    def anchors_of(path: Path) -> set[str]:
        if path not in page_anchors:
            page_anchors[path] = anchors(path.read_text())
        return page_anchors[path]

    for f in files:
        f = f.resolve()
        for n, line in prose_lines(f.read_text()):
            for target in LINK.findall(line):
                where = f"{f.relative_to(root)}:{n}: ({target})"
                if not target or EXTERNAL.match(target):
                    continue
                path_part, _, anchor = target.partition("#")
                if path_part.startswith("/"):
                    problems.append(f"{where} is absolute: links are relative to the page")
                    continue
                dest = (f.parent / path_part).resolve() if path_part else f
                if dest != root and root not in dest.parents:
                    problems.append(f"{where} leads outside the repository")
                    continue
                if not dest.exists():
                    problems.append(f"{where} names no file: {dest.relative_to(root)} does not exist")
                    continue
                targets.append((where, dest))
                if anchor and dest.suffix == ".md" and anchor not in anchors_of(dest):
                    problems.append(f"{where} names no heading of {dest.relative_to(root)}: no #{anchor} "
                                    f"(headings there: {', '.join(sorted(anchors_of(dest))) or 'none'})")
    ignored = git_ignored(root, [d for _, d in targets])
    problems += [f"{where} is ignored by git: a fresh clone has no {d.relative_to(root)}"
                 for where, d in targets if d in ignored]
    return problems


def long_lines(root: Path, files: list[Path], limit: int = LINE_MAX) -> list[str]:
    """`file:line: N characters` for each line over `limit`, outside generated sections (a generated
    table's row cannot wrap; its source is schemas/topics.py)."""
    out = []
    for f in files:
        generated = None
        for n, line in enumerate(f.read_text().split("\n"), 1):
            m = SECTION.search(line)
            if m:
                generated = m.group(2) if (not m.group(1) and m.group(3)) else None
            if len(line) > limit and generated is None:
                out.append(f"{f.resolve().relative_to(root.resolve())}:{n}: {len(line)} characters")
    return out


def test_every_relative_link_and_anchor_resolves():
    problems = broken_links(ROOT, doc_files())
    assert not problems, "broken links:\n" + "\n".join(problems)


def test_readme_is_short_and_no_doc_line_is_too_long():
    n = len((ROOT / "README.md").read_text().splitlines())
    assert n <= README_MAX_LINES, (f"README.md has {n} lines (at most {README_MAX_LINES}): move reference "
                                   "material to docs/ and link it")
    long = long_lines(ROOT, doc_files(protocol=False))
    per_page: dict[str, int] = {}
    for line in long:
        per_page[line.split(":")[0]] = per_page.get(line.split(":")[0], 0) + 1
    pending = {page: n for page, n in LONG_LINES_PENDING.items() if (ROOT / page).exists()}
    new = [line for line in long if line.split(":")[0] not in pending]
    assert not new, f"lines over {LINE_MAX} characters (wrap at ~100):\n" + "\n".join(new)
    for page, n in pending.items():
        assert per_page.get(page, 0) == n, (
            f"{page} has {per_page.get(page, 0)} lines over {LINE_MAX} characters, LONG_LINES_PENDING says {n}: "
            "set it to the new count (0: drop the entry)\n" + "\n".join(x for x in long if x.startswith(page)))


def test_docs_sections_open_and_close_once():
    """Each `<!-- SECTION:name -->` marker (the moved reference, the generated parts) opens once and
    closes once in its page, so a section can be found and regenerated; the README keeps the
    picture and troubleshooting, docs/bus.md the topic table."""
    problems, where = [], {}
    for f in doc_files():
        rel = str(f.relative_to(ROOT))
        opened, stack = set(), []
        for n, line in enumerate(f.read_text().split("\n"), 1):
            for close, name, _ in SECTION.findall(line):
                if not close:
                    if name in opened:
                        problems.append(f"{rel}:{n}: SECTION:{name} opened twice")
                    opened.add(name)
                    stack.append(name)
                elif not stack or stack.pop() != name:
                    problems.append(f"{rel}:{n}: /SECTION:{name} closes no open SECTION:{name}")
        problems += [f"{rel}: SECTION:{name} never closed" for name in stack]
        where[rel] = opened
    assert not problems, "\n".join(problems)
    for rel, names in {"README.md": {"picture", "troubleshooting"}, "docs/bus.md": {"topics", "bus"},
                       "docs/paper.md": {"experiments"}}.items():
        assert names <= where.get(rel, set()), f"{rel} lacks SECTION {', '.join(sorted(names - where[rel]))}"


def test_the_reference_lives_in_docs():
    """One page per service (with its moved section), the bus, deployment and the paper, each linked
    from the README."""
    readme = (ROOT / "README.md").read_text()
    for name in ("recorder", "replay", "shelf", "sim", "learner", "actuator", "operator", "audit", "tsc",
                 "viewer", "foxglove", "launch", "router"):
        page = ROOT / "docs" / "services" / f"{name}.md"
        assert f"<!-- SECTION:{name} -->" in page.read_text(), f"{page} lost its SECTION:{name}"
        assert f"(docs/services/{name}.md" in readme, f"README.md does not link docs/services/{name}.md"
    for page in ("bus", "deploy", "paper"):
        assert f"(docs/{page}.md" in readme, f"README.md does not link docs/{page}.md"


# The checker itself, on links broken on purpose.

def test_checker_catches_a_missing_file_and_a_missing_anchor(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "page.md").write_text("# A page\n\n## Two words: `code`, too\n\n## Again\n## Again\n")
    (tmp_path / "README.md").write_text(
        "# Top\n"
        "[ok](docs/page.md) [ok](docs/page.md#two-words-code-too) [ok](docs/page.md#again-1) [ok](#top)\n"
        "[web](https://example.org/x.md) `[in code](nowhere.md)`\n"
        "```\n[in a fence](nowhere.md)\n```\n"
        "[gone](docs/missing.md)\n"
        "[bad anchor](docs/page.md#three-words)\n"
        "[bad here](#nope) ![img](docs/img/x.png)\n"
        "[out](../outside.md) [abs](/etc/passwd)\n")
    problems = broken_links(tmp_path, [tmp_path / "README.md", tmp_path / "docs" / "page.md"])
    text = "\n".join(problems)
    assert len(problems) == 6, text
    assert "README.md:7: (docs/missing.md) names no file" in text
    assert "README.md:8: (docs/page.md#three-words) names no heading of docs/page.md" in text
    assert "README.md:9: (#nope) names no heading of README.md" in text
    assert "README.md:9: (docs/img/x.png) names no file" in text
    assert "README.md:10: (../outside.md) leads outside the repository" in text
    assert "README.md:10: (/etc/passwd) is absolute" in text


def test_checker_catches_long_lines_but_not_a_generated_table(tmp_path):
    f = tmp_path / "README.md"
    f.write_text("short\n" + "x" * 201 + "\n<!-- SECTION:t (generated: tool) -->\n" + "|" * 300
                 + "\n<!-- /SECTION:t -->\n<!-- SECTION:hand -->\n" + "y" * 250 + "\n<!-- /SECTION:hand -->\n")
    assert long_lines(tmp_path, [f]) == ["README.md:2: 201 characters", "README.md:7: 250 characters"]


def test_slugs_follow_github():
    assert slug("Launching: `make up`, `make mirror`") == "launching-make-up-make-mirror"
    assert slug("The plan lifecycle (the twin as the gate)") == "the-plan-lifecycle-the-twin-as-the-gate"
    assert slug("Where to read more") == "where-to-read-more"
    assert slug("exp1 / exp2") == "exp1--exp2"
    assert slug("See [the bus](docs/bus.md)") == "see-the-bus"


def test_one_command_regenerates_both_pages(tmp_path):
    """`python -m schemas.topics --write` rewrites the README's picture and docs/bus.md's table, and
    says which page lost its section; `--readme PATH` rewrites whatever PATH holds."""
    from schemas import topics
    (tmp_path / "docs").mkdir()
    (tmp_path / "README.md").write_text("# x\n<!-- SECTION:picture -->\nold\n<!-- /SECTION:picture -->\n")
    (tmp_path / "docs" / "bus.md").write_text("# bus\nno table here\n")
    assert topics.write_docs(str(tmp_path)) == ["docs/bus.md has no SECTION:topics"]
    assert topics.picture() in (tmp_path / "README.md").read_text()
    (tmp_path / "docs" / "bus.md").write_text("<!-- SECTION:topics -->\n<!-- /SECTION:topics -->\n")
    assert topics.write_docs(str(tmp_path)) == []
    assert topics.markdown_table() in (tmp_path / "docs" / "bus.md").read_text()
    other = tmp_path / "other.md"
    other.write_text("<!-- SECTION:topics -->\n<!-- /SECTION:topics -->\n")
    assert topics.update_readme(str(other)) == ["topics"]
