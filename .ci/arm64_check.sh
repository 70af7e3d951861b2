#!/usr/bin/env bash
# The car's runtime on a Raspberry Pi's cores, without a Pi: Bookworm's arm64
# Python under qemu-user, with -cpu cortex-a53 (Pi 3, Zero 2 W) and
# cortex-a72 (Pi 4), imports onnxruntime and drives 100 cycles against the
# device emulator, for each onnxruntime release named (default: the lower
# bound of pyproject.toml's range and the release the full venv has).
#
#   .ci/arm64_check.sh FULL_VENV [ONNXRUNTIME_VERSION ...]
#
# FULL_VENV is the development venv (echodrive[all]): it trains and exports a
# small ONNX model and runs the emulator on this machine, as the desk does for
# the car. Needs debootstrap (.ci/system-packages.sh), the Debian mirror and
# PyPI. The arm64 Python is Bookworm's (3.11.2, the Pi's), unpacked from
# debootstrap's downloads without running any of it; the aarch64 wheels come
# from PyPI through the full venv's pip (--platform), so nothing here needs
# binfmt_misc. qemu-user is Debian 13's (10.0), fetched with apt into the cache
# on lists of its own (the system's apt setup is not touched): Bookworm's 7.2
# crashes (SIGSEGV, on every -cpu) importing onnxruntime 1.28 and later, which
# 10.0 runs. Rootfs and qemu are kept in ECHODRIVE_ARM64_CACHE (default
# /var/tmp/echodrive-arm64) for the next run. Prints one line per release and
# core; exits 1 if any fails.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=.ci/desk.sh
. .ci/desk.sh
use_full_venv "${1:-}" "$0 FULL_VENV [ONNXRUNTIME_VERSION ...]  (a venv with echodrive[all])"
shift
for tool in apt-get debootstrap dpkg-deb; do
    command -v "$tool" >/dev/null || { echo "arm64 check: $tool missing (bash .ci/system-packages.sh)" >&2; exit 2; }
done
cache="${ECHODRIVE_ARM64_CACHE:-/var/tmp/echodrive-arm64}"
mirror="${ECHODRIVE_DEBIAN_MIRROR:-http://deb.debian.org/debian}"
cpus=(cortex-a53 cortex-a72)

versions=("$@")
if ((${#versions[@]} == 0)); then
    lower="$(grep -oE '"onnxruntime>=[0-9.]+' pyproject.toml | grep -oE '[0-9.]+$')"
    newest="$("$full/bin/python" -c 'import importlib.metadata as m; print(m.version("onnxruntime"))')"
    versions=("$lower")
    [[ "$newest" == "$lower" ]] || versions+=("$newest")
fi

work="$(mktemp -d "${TMPDIR:-/tmp}/echodrive-arm64-XXXXXX")"
cleanup() {
    kill_emulator
    rm -rf "$work"
}
trap cleanup EXIT
t0=$SECONDS
step() { echo "== arm64: $* ($((SECONDS - t0)) s)"; }

root="$cache/rootfs"
if [[ ! -x "$root/usr/bin/python3.11" ]]; then
    step "Bookworm arm64 Python from $mirror (kept in $cache)"
    rm -rf "$cache/download" "$root"
    debootstrap --download-only --arch=arm64 --variant=minbase \
        --include=python3-minimal,libpython3.11-stdlib bookworm "$cache/download" "$mirror" \
        >"$work/debootstrap.log" 2>&1 || { tail -20 "$work/debootstrap.log" >&2; exit 1; }
    # Bookworm is merged-/usr: the links first, and tar must keep them.
    mkdir -p "$root/usr/bin" "$root/usr/sbin" "$root/usr/lib"
    for d in bin sbin lib; do ln -s "usr/$d" "$root/$d"; done
    for deb in "$cache"/download/var/cache/apt/archives/*.deb; do
        dpkg-deb --fsys-tarfile "$deb" | tar -x --keep-directory-symlink -C "$root"
    done
    rm -rf "$cache/download"
fi
qemu="$cache/qemu/usr/bin/qemu-aarch64"
if [[ ! -x "$qemu" ]]; then
    step "qemu-user from Debian 13 (kept in $cache)"
    apt_dir="$cache/apt"
    rm -rf "$apt_dir" "$cache/qemu"
    mkdir -p "$apt_dir/lists/partial" "$apt_dir/archives/partial"
    echo "deb $mirror trixie main" >"$apt_dir/sources.list"
    apt_opts=(-o "Dir::Etc::SourceList=$apt_dir/sources.list" -o "Dir::Etc::SourceParts=/dev/null"
        -o "Dir::State::Lists=$apt_dir/lists" -o "Dir::Cache::Archives=$apt_dir/archives"
        -o "APT::Sandbox::User=root" -o "Debug::NoLocking=1")
    apt-get "${apt_opts[@]}" update -qq
    (cd "$apt_dir" && apt-get "${apt_opts[@]}" download qemu-user >/dev/null)
    dpkg-deb -x "$apt_dir"/qemu-user_*.deb "$cache/qemu"
    rm -rf "$apt_dir"
fi
arm_python() {  # arm_python CPU SITE ARGS...: Bookworm's python3.11 on that core
    local cpu="$1" site="$2"
    shift 2
    PYTHONPATH="$site" PYTHONNOUSERSITE=1 "$qemu" -L "$root" -cpu "$cpu" \
        "$root/usr/bin/python3.11" "$@"
}
arm_python cortex-a53 "" -c 'import platform, sys; print("arm64 Python", sys.version.split()[0], platform.machine())'

step "the wheel, and a small ONNX model from the full venv"
wheel="$(PYTHON="$full/bin/python" bash .ci/build_wheel.sh "$work/dist" | tail -1)"
"$full/bin/echodrive" train --algo mlp-sarsa --iterations 20 --seed 0 --out "$work/run" \
    --no-progress >/dev/null
"$full/bin/echodrive" export "$work/run" --out "$work/model" >/dev/null
model="$work/model/policy.onnx"
cd "$work"  # never the repository: its echodrive/ folder would shadow the installed one

# The wheel's own runtime requirements but onnxruntime's, which each release replaces
# (so releases outside pyproject's range can be checked too).
mapfile -t requirements < <("$full/bin/python" - "$wheel" <<'EOF'
import sys, zipfile
from email.parser import Parser
wheel = zipfile.ZipFile(sys.argv[1])
meta = next(n for n in wheel.namelist() if n.endswith(".dist-info/METADATA"))
for req in Parser().parsestr(wheel.read(meta).decode()).get_all("Requires-Dist"):
    if "extra ==" not in req and not req.startswith("onnxruntime"):
        print(req)
EOF
)

results=()
failed=0
for version in "${versions[@]}"; do
    step "onnxruntime $version: aarch64 wheels from PyPI"
    deps="$work/site-$version"
    quiet "$full/bin/pip" install -q --target "$deps" --only-binary=:all: \
        --platform manylinux2014_aarch64 --platform manylinux_2_28_aarch64 \
        --python-version 3.11 --implementation cp --abi cp311 \
        "${requirements[@]}" "onnxruntime==$version"
    rm -rf "$work/echodrive-site"
    quiet "$full/bin/pip" install -q --target "$work/echodrive-site" --no-deps "$wheel"
    site="$work/echodrive-site:$deps"
    for cpu in "${cpus[@]}"; do
        s=$SECONDS
        rc=0
        arm_python "$cpu" "$site" -c 'import onnxruntime, numpy' >"$work/import.log" 2>&1 || rc=$?
        if [[ "$rc" != 0 ]]; then
            why="$(grep -m1 -E '^qemu:|compiled using NumPy|Error: ' "$work/import.log" \
                || tail -1 "$work/import.log")"
            line="onnxruntime $version on $cpu: FAILED to import (exit $rc): $why"
            results+=("$line"); echo "$line"; failed=1; continue
        fi
        import_s=$((SECONDS - s))
        start_emulator
        s=$SECONDS
        rc=0
        arm_python "$cpu" "$site" -m echodrive run --model "$model" --link "$link" \
            --max-steps 100 --duration 600 --summary "$work/s.json" 2>"$work/run.log" || rc=$?
        run_s=$((SECONDS - s))
        stop_emulator
        figure="$("$full/bin/python" - "$work/s.json" <<'EOF' 2>&1
import json, sys
s = json.load(open(sys.argv[1]))
assert s["stop_reason"] == "max_steps" and s["cycles"] == 100 and s["error"] is None, s
print(f'{s["cycles"]} cycles at {s["cycle_rate_hz"]:.0f} Hz, p99 {s["latency_us_p99"]:.0f} us, '
      f'{s["frames_faulted"]} faulted')
EOF
)" || rc=1
        if [[ "$rc" == 0 ]]; then
            line="onnxruntime $version on $cpu: import ok ($import_s s), drove $figure (run $run_s s)"
        else
            line="onnxruntime $version on $cpu: FAILED to drive (exit $rc): $(tail -3 "$work/run.log" | tr '\n' ' ') $figure"
            failed=1
        fi
        results+=("$line")
        echo "$line"
        rm -f "$work/s.json"
    done
    rm -rf "$deps"
done

echo "arm64 check $( ((failed)) && echo FAILED || echo passed) in $((SECONDS - t0)) s ($("$qemu" --version | head -1)):"
for line in "${results[@]}"; do echo "  $line"; done
exit "$failed"
