"""The car's wheel comes from a clean tree (.ci/build_wheel.sh), never from a stale build/.

A plain ``pip wheel .`` reuses build/: a module deleted from the repository
(here a ``ghost.py`` left in build/lib) stays in the wheel the car installs.
The test works on a copy of the tree, so the repository's own build/ is not touched.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("git") is None, reason="copies the tree with git ls-files")
def test_a_module_left_in_build_does_not_reach_the_wheel(tmp_path):
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"],
        cwd=ROOT, capture_output=True, text=True, check=True,
    ).stdout.split()  # fmt: skip
    tree = tmp_path / "tree"
    for name in files:
        if (ROOT / name).is_file():
            (tree / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, tree / name)
    ghost = tree / "build/lib/echodrive/deploy/ghost.py"
    ghost.parent.mkdir(parents=True)
    ghost.write_text("GHOST = 'a module deleted from the repository'\n")
    done = subprocess.run(
        ["bash", str(tree / ".ci/build_wheel.sh"), str(tmp_path / "dist")],
        capture_output=True, text=True, timeout=600, check=False,
        env={**os.environ, "PYTHON": sys.executable},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    wheel = Path(done.stdout.strip().splitlines()[-1])
    names = zipfile.ZipFile(wheel).namelist()
    assert "echodrive/deploy/runtime.py" in names and "echodrive/sim/env.py" in names
    assert not any(n.endswith("ghost.py") for n in names)
    assert not (tree / "build").exists()
