#!/usr/bin/env bash
# System packages the test suite needs beyond Python: the AVR toolchain and
# simavr for the firmware-in-the-loop tests; systemd for `systemd-analyze
# verify` and `security` on the service's unit (tests/deploy/test_systemd_unit.py)
# and, with python3-seccomp, its syscall filter (tests/deploy/test_service_sandbox.py);
# debootstrap for the arm64 check (.ci/arm64_check.sh; its qemu is Debian 13's);
# chromium and chromium-driver for the live page's browser tests
# (tests/deploy/test_dashboard_browser.py, driven by selenium).
# Debian/Ubuntu; fails loudly.
set -euo pipefail
PACKAGES=(gcc-avr avr-libc avrdude simavr libsimavr-dev libelf-dev pkg-config gcc make
    systemd python3-seccomp debootstrap chromium chromium-driver)
missing=()
for p in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if ((${#missing[@]} == 0)); then
    exit 0
fi
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
if ! command -v apt-get >/dev/null; then
    echo "system-packages: no apt-get here; install ${missing[*]} by hand" >&2
    exit 1
fi
echo "system-packages: installing ${missing[*]}"
$SUDO apt-get update -qq
$SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null \
    || { echo "system-packages: apt-get could not install ${missing[*]}" >&2; exit 1; }
pkg-config --exists simavr || { echo "system-packages: pkg-config cannot find simavr" >&2; exit 1; }
