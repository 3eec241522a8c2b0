"""The repository speaks of the product only: no text names how it was developed."""

import re
import subprocess

from conftest import REPO

# Patterns of development talk: numbered rounds of work and tracker entries, work passed between people, remarks on
# the machines the work ran on, run and candidate names, and a design file that is not in the repository. A letter
# in brackets keeps each pattern from matching its own source text, and the examples below are built from pieces for
# the same reason: this file is checked too.
DEVELOPMENT_TALK = re.compile(
    r"\bs[e]ssions?[ -]\d+|\bi[s]sues? #?\d+|\bhan[d]-?over\b|\bl[e]nt (?:gpu|machine)|\bid[l]e 2-core\b"
    r"|\bthi[s] project's\b|\bw[o]rk rounds?\b|\bc[a]ndidates? [a-z]{0,3}\d+\b|\bc[a]ndidate [a-z]\d"
    r"|\bd[e]velopment machines?\b",
    re.I,
)
OUTSIDE_DESIGN = re.compile(r"\bDESIGN\.md\b")  # case-sensitive: docs/design.md is the repository's own
BINARY = (".pt", ".onnx", ".png", ".parquet")


def _tracked_text_files() -> list:
    listed = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    return [REPO / name for name in listed if not name.endswith(BINARY) and (REPO / name).is_file()]


def _offending_lines(path) -> list[str]:
    text = path.read_text(errors="replace")
    return [
        f"{path.relative_to(REPO)}:{number}: {line.strip()[:100]}"
        for number, line in enumerate(text.splitlines(), 1)
        if DEVELOPMENT_TALK.search(line) or OUTSIDE_DESIGN.search(line)
    ]


def test_no_tracked_text_talks_about_how_it_was_developed():
    found = [line for path in _tracked_text_files() for line in _offending_lines(path)]
    assert not found, "\n".join(found)


def test_the_patterns_catch_development_talk():
    caught = [
        "fixed in sess" + "ion 43",
        "see iss" + "ue 14",
        "the hand" + "over checkpoints",
        "on a le" + "nt GPU machine",
        "this proj" + "ect's id" + "le 2-core machine",
        "cand" + "idate P2 shipped",
        "on the devel" + "opment machine",
        "as DES" + "IGN.md section 8 says",
    ]
    passed = ["session.run(None, inputs)", "docs/design.md", "a 2-core AMD EPYC", "the served model's issues list"]
    assert all(DEVELOPMENT_TALK.search(text) or OUTSIDE_DESIGN.search(text) for text in caught)
    assert not any(DEVELOPMENT_TALK.search(text) or OUTSIDE_DESIGN.search(text) for text in passed)
