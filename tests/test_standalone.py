"""The repository stands on its own: no tracked file points outside it, and the pages the
README names exist. Pure Python (git and the files only), no JAX."""

from __future__ import annotations

import os
import re
import subprocess

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
THIS = os.path.relpath(os.path.abspath(__file__), ROOT).replace(os.sep, "/")
# Pointers to working material that users never see. Written in pieces so that this file
# does not match itself even if it were scanned.
FORBIDDEN = ("../" + "shared", "shared" + "/spec", "MODEL" + ".md", "INTERFACES" + ".md")


def _tracked_files() -> list[str]:
    # The tests run from a checkout (CI clones the repository); without git there is
    # nothing to check, which is a failure, not a pass.
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True,
                         check=True).stdout
    return [p for p in out.decode("utf-8").split("\0") if p]


def test_no_tracked_file_points_outside_the_repository():
    offenders = []
    for rel in _tracked_files():
        if rel == THIS:
            continue
        path = os.path.join(ROOT, rel)
        if not os.path.isfile(path):  # deleted in the working tree, or a submodule
            continue
        with open(path, "rb") as fh:
            data = fh.read()
        text = data.decode("utf-8", errors="replace")
        for needle in FORBIDDEN:
            if needle in text:
                line = text.count("\n", 0, text.index(needle)) + 1
                offenders.append(f"{rel}:{line}: {needle}")
    assert not offenders, "references outside the repository:\n" + "\n".join(offenders)


def test_model_and_interfaces_pages_exist():
    for page in ("docs/model.md", "docs/interfaces.md"):
        assert os.path.isfile(os.path.join(ROOT, page)), page


def test_every_docs_page_named_in_the_readme_exists():
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as fh:
        readme = fh.read()
    named = sorted(set(re.findall(r"docs/[A-Za-z0-9_.\-/]*?\.md", readme)))
    assert "docs/model.md" in named and "docs/interfaces.md" in named, named
    missing = [p for p in named if not os.path.isfile(os.path.join(ROOT, p))]
    assert not missing, f"README.md names pages that do not exist: {missing}"
