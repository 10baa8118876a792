"""The documentation: the README stays a short user guide, every relative link in
README.md, docs/**/*.md and benchmarks/README.md resolves (files and heading
anchors), and the README's "Two commands" section keeps the commands CI runs.

Pure Python, no Blender.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
MAX_README_LINES = 150

FENCE = re.compile(r"^\s*(```|~~~)")
HEADING = re.compile(r"^\s{0,3}(#{1,6})\s+(.*?)\s*#*\s*$")
# [text](target) or ![alt](target), with an optional "title"; target without spaces
LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
INLINE_CODE = re.compile(r"(`+)(?:(?!\1).)+?\1")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def doc_files() -> list[Path]:
    files = [README, ROOT / "benchmarks" / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    return [f for f in files if f.is_file()]


def prose_lines(text: str):
    """(line number, line) of the lines outside fenced code blocks."""
    fenced = False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            yield number, line


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: link text kept, markup and punctuation dropped,
    lower case, spaces to hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = re.sub(r"<[^>]+>", "", text)
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for _, line in prose_lines(path.read_text(encoding="utf-8")):
        match = HEADING.match(line)
        if not match:
            continue
        base = slug(match.group(2))
        count = seen.get(base, 0)
        seen[base] = count + 1
        out.add(base if count == 0 else f"{base}-{count}")
    return out


def links(path: Path):
    """(line number, target) of every link outside code."""
    for number, line in prose_lines(path.read_text(encoding="utf-8")):
        for match in LINK.finditer(INLINE_CODE.sub("", line)):
            yield number, match.group(1)


def test_slug_matches_github():
    assert slug("Scale: GPUs, clusters, shards") == "scale-gpus-clusters-shards"
    assert slug("Data format (v1)") == "data-format-v1"
    assert slug("What `verify` checks") == "what-verify-checks"
    assert slug("Experiment: more views, better shapes (cars, CPU)") == \
        "experiment-more-views-better-shapes-cars-cpu"


def test_readme_is_short():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= MAX_README_LINES, \
        f"README.md has {len(lines)} lines (at most {MAX_README_LINES}); move detail into docs/"


def test_relative_links_resolve():
    files = doc_files()
    assert README in files and (ROOT / "docs" / "design.md") in files
    problems = []
    cache: dict[Path, set[str]] = {}
    for doc in files:
        for number, target in links(doc):
            if SCHEME.match(target) or target.startswith("//"):
                continue  # absolute URL: not checked here
            file_part, _, anchor = target.partition("#")
            where = f"{doc.relative_to(ROOT)}:{number}: {target}"
            dest = (doc.parent / file_part).resolve() if file_part else doc
            if not dest.exists():
                problems.append(f"{where}: {file_part} does not exist")
                continue
            if anchor:
                if dest.is_dir() or dest.suffix.lower() != ".md":
                    problems.append(f"{where}: anchor into a file that is not markdown")
                    continue
                if dest not in cache:
                    cache[dest] = anchors(dest)
                if anchor.lower() not in cache[dest]:
                    problems.append(f"{where}: no heading with anchor #{anchor} in {dest.relative_to(ROOT)}")
    assert not problems, "\n".join(problems)


def test_two_commands_section_keeps_the_ci_commands():
    text = README.read_text(encoding="utf-8")
    match = re.search(r"^## Two commands\s*$(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert match, 'README.md has no "## Two commands" section'
    section = match.group(1)
    assert "pip install -e '.[test]'" in section
    assert "python -m pytest" in section


def test_every_benchmark_script_starts():
    """The commands benchmarks/README.md prints stay runnable: each script imports what it
    uses (from the package and from its sibling scripts) and answers --help."""
    import subprocess
    import sys

    scripts = sorted(p for p in (ROOT / "benchmarks").glob("*.py") if p.name != "common.py")
    assert len(scripts) >= 8
    for script in scripts:
        done = subprocess.run([sys.executable, str(script), "--help"], cwd=ROOT, capture_output=True, text=True,
                              timeout=120)
        assert done.returncode == 0 and "usage:" in done.stdout, (script.name, done.stderr[-500:])
