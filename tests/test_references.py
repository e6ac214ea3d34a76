"""Every reference in the repo points at something in the repo.

The project documents itself (docs/, README.md, the module docstrings): a comment that cites a
file, a README section or a document outside the repository sends the reader nowhere. Checked
over every text file of the checkout (tracked or new, not ignored):

* a path under one of the repo's top-level folders (``rtdaemon/cycle/loop.py``,
  ``tests/loop/test_loop_levels.py::test_x``, ``config/plants/dcra7_as_built.yaml``) exists;
* a relative Markdown link (``[decisions](decisions.md)``) resolves from its file;
* a section cited by name (``README, "Two processes"``, ``docs/decisions.md, "The cycle"``) is
  the start of a heading or of a bold entry in that document;
* nothing cites the design notes or the shared folder the project was written from (they are
  not shipped); the names are assembled below so this file does not cite them either.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

TEXT_SUFFIXES = {
    ".py",
    ".md",
    ".yaml",
    ".yml",
    ".toml",
    ".dbc",
    ".urdf",
    ".service",
    ".sh",
    ".txt",
    ".cfg",
    ".ini",
    ".json",
}
SKIP_DIRS = {
    ".git",
    ".venv",
    "venv",
    "runs",
    "build",
    "dist",
    "__pycache__",
    ".pytest_cache",
    ".mypy_cache",
    ".ruff_cache",
    ".hypothesis",
}
TOP_FOLDERS = (
    "config",
    "rtdaemon",
    "drivers",
    "sim_bus",
    "tests",
    "benchmarks",
    "systemd",
    "docs",
    ".ci",
)

# A path token: a top-level folder, then path characters; not part of a longer path
# (``<site-packages>/config/...``, ``/opt/x/tests/...``) and not a dotted module name.
PATH_RE = re.compile(
    r"(?<![\w/.<>$-])((?:"
    + "|".join(re.escape(t) for t in TOP_FOLDERS)
    + r")/[\w./*{},<>-]*[\w*}>])"
)
LINK_RE = re.compile(r"\]\(([^)\s#]+)(?:#[^)]*)?\)")
SECTION_RE = re.compile(r"\b((?:README|docs/\w+)(?:\.md)?)[,:]?\s+\"([^\"]+)\"")
FORBIDDEN = (
    re.compile(r"\b" + "DES" + "IGN" + r"\b"),  # the design notes and their section numbers
    re.compile(re.escape(".." + "/" + "shared")),  # the folder beside the repository
    re.compile(r"\b" + "shared" + "/" + "paper" + r"\b"),
    re.compile(r"\bof the " + "design" + r"\b"),  # a section number of those notes
)


def _files() -> list[Path]:
    if (ROOT / ".git").exists() and shutil.which("git"):
        out = subprocess.run(
            ["git", "ls-files", "-co", "--exclude-standard"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split("\n")
        paths = [ROOT / p for p in out if p]
    else:  # an unpacked source tree without git
        paths = [
            p
            for p in ROOT.rglob("*")
            if not any(
                part in SKIP_DIRS or part.endswith(".egg-info")
                for part in p.relative_to(ROOT).parts
            )
        ]
    return sorted(
        p
        for p in paths
        if p.is_file()
        and (p.suffix in TEXT_SUFFIXES or p.relative_to(ROOT).as_posix() == ".ci/run")
    )


FILES = _files()


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8", errors="replace")


def _exists(ref: str) -> bool:
    """A path reference exists: literally, or as a glob (``config/scenarios/*.yaml``), or
    every alternative of a brace list (``rtdaemon/tools/{calibrate,bench}.py``)."""
    ref = ref.split("::")[0].rstrip(".,;:")
    if "<" in ref:  # a placeholder (``runs/<run>/``, ``tests/<dir>``): check the part before it
        ref = ref[: ref.index("<")].rstrip("/")
        return not ref or (ROOT / ref).exists()
    brace = re.search(r"\{([^}]*)\}", ref)
    if brace:
        return all(
            _exists(ref[: brace.start()] + alt + ref[brace.end() :])
            for alt in brace.group(1).split(",")
        )
    if "*" in ref:
        return any(ROOT.glob(ref))
    return (ROOT / ref).exists()


def _anchors(doc: Path) -> list[str]:
    """What a section citation may name in ``doc``: its headings and bold entries."""
    text = _text(doc)
    heads = [m.group(1) for m in re.finditer(r"^#+\s+(.+?)\s*$", text, re.M)]
    bold = [m.group(1) for m in re.finditer(r"\*\*(.+?)\*\*", text, re.S)]
    return [" ".join(a.split()) for a in heads + bold]


def _where(path: Path, text: str, pos: int) -> str:
    return f"{path.relative_to(ROOT)}:{text.count(chr(10), 0, pos) + 1}"


def test_the_scan_sees_the_repo():
    names = {p.relative_to(ROOT).as_posix() for p in FILES}
    assert {"README.md", "rtdaemon/cycle/loop.py", "docs/architecture.md", ".ci/run"} <= names


def test_no_reference_outside_the_repo():
    bad = []
    for path in FILES:
        text = _text(path)
        for pattern in FORBIDDEN:
            bad += [
                f"{_where(path, text, m.start())}: {m.group(0)!r}" for m in pattern.finditer(text)
            ]
    assert not bad, "references to documents that are not in the repo:\n" + "\n".join(bad)


def test_every_path_reference_exists():
    bad = []
    for path in FILES:
        text = _text(path)
        for m in PATH_RE.finditer(text):
            if not _exists(m.group(1)):
                bad.append(f"{_where(path, text, m.start())}: {m.group(1)}")
    assert not bad, "paths that do not exist:\n" + "\n".join(bad)


def test_every_markdown_link_resolves():
    bad = []
    for path in FILES:
        if path.suffix != ".md":
            continue
        text = _text(path)
        for m in LINK_RE.finditer(text):
            target = m.group(1)
            if re.match(r"[a-z]+:", target):  # http:, mailto:
                continue
            if not (path.parent / target).exists():
                bad.append(f"{_where(path, text, m.start())}: {target}")
    assert not bad, "links that do not resolve:\n" + "\n".join(bad)


def test_every_cited_section_exists():
    bad = []
    anchors: dict[str, list[str]] = {}
    for path in FILES:
        text = _text(path)
        for m in SECTION_RE.finditer(text):
            doc = m.group(1) if m.group(1).endswith(".md") else m.group(1) + ".md"
            section = " ".join(m.group(2).split())
            target = ROOT / doc
            if not target.is_file():
                bad.append(f"{_where(path, text, m.start())}: {doc} does not exist")
                continue
            names = anchors.setdefault(doc, _anchors(target))
            if not any(a.startswith(section) for a in names):
                bad.append(f"{_where(path, text, m.start())}: {doc} has no section {section!r}")
    assert not bad, "sections cited that do not exist:\n" + "\n".join(bad)


@pytest.mark.parametrize("doc", ["docs/architecture.md", "docs/equations.md", "docs/decisions.md"])
def test_the_docs_exist_and_the_readme_links_them(doc):
    assert (ROOT / doc).is_file()
    assert f"]({doc})" in _text(ROOT / "README.md")


def test_the_architecture_names_every_module():
    """docs/architecture.md's tree stays the repo's: a module added or moved is named there."""
    text = _text(ROOT / "docs" / "architecture.md")
    missing = [
        p.relative_to(ROOT).as_posix()
        for p in FILES
        if p.suffix == ".py"
        and p.name != "__init__.py"
        and p.relative_to(ROOT).parts[0] in ("rtdaemon", "drivers", "sim_bus")
        and p.name not in text
    ]
    assert not missing, "modules docs/architecture.md does not name: " + ", ".join(missing)
