# What the car's checks (.ci/bare_install_check.sh, .ci/arm64_check.sh) take
# from the desk; sourced, not run.
#
# use_full_venv PATH USAGE: sets $full to the development venv (echodrive[all])
#   at PATH, or prints USAGE and exits 2.
# start_emulator (after $full and $work are set): the full venv's device emulator in lockstep on a pty; sets
#   $link (its serial URL) and $emulator_pid. Returns 1, with its log's tail
#   on stderr, if it exits before announcing itself.
# stop_emulator: stops it; kill_emulator is the same for an EXIT trap.
# quiet CMD ...: CMD with pip's warnings about this machine's missing index
#   folders (and its resolver's notes on --target installs) dropped.
emulator_pid=""

use_full_venv() {
    if [[ -z "$1" || ! -x "$1/bin/echodrive" ]]; then
        echo "usage: $2" >&2
        exit 2
    fi
    full="$(cd "$1" && pwd)"
    export SDL_VIDEODRIVER=dummy PYGAME_HIDE_SUPPORT_PROMPT=1 PIP_DISABLE_PIP_VERSION_CHECK=1
}

start_emulator() {
    # Emptied here, not by the redirection below: the loop could otherwise read the
    # last emulator's announcement before the new one's shell has truncated the file.
    : >"$work/emu.out"
    "$full/bin/echodrive" emulate --mode lockstep --link-kind serial --seed 1 \
        >"$work/emu.out" 2>"$work/emu.log" &
    emulator_pid=$!
    for _ in $(seq 1200); do  # numba may compile first: up to 120 s
        [[ -s "$work/emu.out" ]] && break
        if ! kill -0 "$emulator_pid" 2>/dev/null; then
            echo "the emulator exited: $(tail -5 "$work/emu.log")" >&2
            return 1
        fi
        sleep 0.1
    done
    local kind path
    read -r kind path <"$work/emu.out" || { echo "no announcement from the emulator" >&2; return 1; }
    [[ "$kind" == serial ]] || { echo "unexpected emulator announcement: $kind $path" >&2; return 1; }
    link="serial:$path"  # the emulator and the host both default to 250,000 baud
}

stop_emulator() {
    if [[ -n "$emulator_pid" ]]; then
        kill "$emulator_pid" 2>/dev/null && wait "$emulator_pid" 2>/dev/null || true
    fi
    emulator_pid=""
}

kill_emulator() {
    if [[ -n "$emulator_pid" ]] && kill -0 "$emulator_pid" 2>/dev/null; then
        stop_emulator
    fi
}

quiet() {
    "$@" 2> >(grep -v -e "is ignored: it is neither a file nor a directory" \
        -e "dependency resolver does not currently" -e "which is incompatible" >&2)
}
