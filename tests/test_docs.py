"""What the documentation names exists: every file path written in the README, docs/, the
benchmarks' README, the docstrings and the scripts (cross-references between docstrings are
checked by the API documentation's build, scripts/docs, run by CI with warnings as errors)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# a path into one of the project's folders, written in prose or code
PATH = re.compile(r"(?<![\w/.-])((?:src|tests|scripts|benchmarks|docs|configs|docker|examples)/[\w./-]*\w)")
PLACEHOLDER = re.compile(r"[*<>{}]|NAME|/test_$")


def documents() -> list[Path]:
    found = [
        *ROOT.glob("*.md"),
        *ROOT.glob("docs/*.md"),
        *ROOT.glob("benchmarks/*.md"),
        ROOT / "Dockerfile",
        ROOT / "docker-compose.yml",
        *ROOT.glob("scripts/*"),
        *ROOT.glob("benchmarks/*.py"),
        *(ROOT / "src").rglob("*.py"),
        *ROOT.glob("tests/**/*.py"),
        *ROOT.glob("examples/*"),
    ]
    here = Path(__file__).resolve()  # this file names stale paths on purpose
    return [p for p in found if p.is_file() and "__pycache__" not in p.parts and p.resolve() != here]


def test_every_path_the_documentation_names_exists() -> None:
    missing = []
    for doc in documents():
        for match in PATH.finditer(doc.read_text(errors="replace")):
            ref = match.group(1).rstrip(".").split("#")[0]
            if PLACEHOLDER.search(ref):
                continue
            if not (ROOT / ref).exists():
                missing.append(f"{doc.relative_to(ROOT)}: {ref}")
    assert not missing, "paths that name nothing:\n" + "\n".join(missing)


def test_the_checker_finds_a_stale_path(tmp_path: Path) -> None:
    text = "see `tests/test_fast_path.py` and src/ndmpc/record.py, and tests/test_docs.py"
    refs = [m.group(1) for m in PATH.finditer(text)]
    assert refs == ["tests/test_fast_path.py", "src/ndmpc/record.py", "tests/test_docs.py"]
    assert [r for r in refs if not (ROOT / r).exists()] == refs[:2]
