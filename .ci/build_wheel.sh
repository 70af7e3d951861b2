#!/usr/bin/env bash
# The car's wheel, built from a clean tree:
#
#   .ci/build_wheel.sh [DIST]      (DIST defaults to dist/; PYTHON=... picks the interpreter)
#
# pip's in-tree build copies the packages into build/ and reuses what it finds
# there, so a module deleted from the repository stays in every later wheel.
# This removes build/ before and after, builds with `pip wheel --no-deps`, and
# then checks that every file in the wheel's echodrive/ is one of the tree's
# (setup.py maps sim/, train/, deploy/ and firmware_bridge/ into echodrive/).
# Prints the wheel's path as its last line.
set -euo pipefail
cd "$(dirname "$0")/.."
dist="${1:-dist}"
python="${PYTHON:-python3}"
mkdir -p "$dist"
dist="$(cd "$dist" && pwd)"
rm -rf build
rm -f "$dist"/echodrive-*.whl
trap 'rm -rf build' EXIT
# pip -q still warns about extra index folders that do not exist on a machine.
"$python" -m pip wheel -q --no-deps -w "$dist" . \
    2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
wheel="$(ls "$dist"/echodrive-*.whl)"
"$python" - "$wheel" <<'EOF'
import sys
import zipfile
from pathlib import Path

MAPPED = {"sim", "train", "deploy", "firmware_bridge"}  # setup.py's ROOTS
stale = []
for name in zipfile.ZipFile(sys.argv[1]).namelist():
    parts = Path(name).parts
    if parts[0] != "echodrive":
        continue  # the .dist-info folder
    tree = Path(*parts[1:]) if len(parts) > 2 and parts[1] in MAPPED else Path(name)
    if not tree.is_file():
        stale.append(name)
if stale:
    sys.exit(f"build_wheel: the wheel holds files the tree does not have: {', '.join(stale)}")
EOF
echo "$wheel"
