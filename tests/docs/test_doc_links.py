"""Every document a document names exists: the README, protocol.md, docs/*, firmware/README.md."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCUMENTS = sorted(
    [
        ROOT / "README.md",
        ROOT / "protocol.md",
        ROOT / "firmware" / "README.md",
        *(ROOT / "docs").glob("*.md"),
    ]
)
#: Top-level directories whose paths a document may name in backticks.
TREE = ("packaging", "docs", "firmware", "tests", "benchmarks", "src", ".ci")
#: Paths that exist only after a build.
BUILT = ("firmware/build/", "firmware/build-mega/")

LINK = re.compile(r"\]\(([^)\s]+)\)")
MD_NAME = re.compile(r"(?<![\w/.-])([\w][\w./-]*\.md)\b")
CODE_PATH = re.compile(r"`([^`\s]+)`")


def named_paths(doc: Path) -> list[tuple[str, list[Path]]]:
    """(what the text says, the places it may refer to) for every path a document names."""
    text = doc.read_text(encoding="utf-8")
    out: list[tuple[str, list[Path]]] = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue
        out.append((target, [doc.parent / target.split("#")[0]]))
    for name in MD_NAME.findall(text):
        out.append((name, [doc.parent / name, ROOT / name]))
    for token in CODE_PATH.findall(text):
        path = token.split(":")[0].rstrip(".,")
        if path.startswith(TREE) and "/" in path and not path.startswith(BUILT):
            if any(c in path for c in "*<>{}$%"):
                continue  # a pattern or a placeholder, not a path
            out.append((path, [ROOT / path]))
    return out


def test_the_documents_are_found() -> None:
    names = {d.relative_to(ROOT).as_posix() for d in DOCUMENTS}
    assert {"README.md", "protocol.md", "firmware/README.md", "docs/kinematics.md"} <= names


@pytest.mark.parametrize("doc", DOCUMENTS, ids=lambda d: d.relative_to(ROOT).as_posix())
def test_every_named_document_exists(doc: Path) -> None:
    missing = [said for said, places in named_paths(doc) if not any(p.exists() for p in places)]
    assert missing == [], f"{doc.relative_to(ROOT)} names missing files: {missing}"


def test_the_check_sees_a_missing_document(tmp_path: Path) -> None:
    doc = tmp_path / "x.md"
    doc.write_text("see KINEMATICS.md and [the notes](notes.md) and `docs/nothing.md`\n")
    found = {said for said, places in named_paths(doc) if not any(p.exists() for p in places)}
    assert found == {"KINEMATICS.md", "notes.md", "docs/nothing.md"}
