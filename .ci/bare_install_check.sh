#!/usr/bin/env bash
# The car's install, checked the way a Raspberry Pi gets it: the wheel built as
# docs/raspberry-pi.md says (.ci/build_wheel.sh), installed with no extras into a fresh venv.
#
#   .ci/bare_install_check.sh FULL_VENV      (or ECHODRIVE_FULL_VENV=FULL_VENV)
#
# FULL_VENV is the development venv (echodrive[all]); it trains and exports the
# two models and runs the device emulator, as the desk does for the car. In the
# bare venv this checks: torch, pygame, numba, gymnasium (and onnx, matplotlib,
# ray) are not importable; `--version`, `--help`, bare `echodrive` and every
# subcommand's `--help` work; a command that needs an extra refuses in one line
# (so do `run --mcap`, `telemetry convert` and `run --web` without their extras);
# `echodrive run` drives the emulator for a few seconds with the ONNX and with
# the Q-table model; `telemetry summarize` reads what it wrote; `bench runtime`
# times the two files. Exits non-zero at the first failure, naming the step.
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=.ci/desk.sh
. .ci/desk.sh
use_full_venv "${1:-${ECHODRIVE_FULL_VENV:-}}" \
    "$0 FULL_VENV  (a venv with echodrive[all] installed; or set ECHODRIVE_FULL_VENV)"

work="$(mktemp -d "${TMPDIR:-/tmp}/echodrive-bare-XXXXXX")"
cleanup() {
    kill_emulator
    rm -rf "$work"
}
trap cleanup EXIT

t0=$SECONDS
step() { echo "== bare install: $* ($((SECONDS - t0)) s)"; }
fail() { echo "bare install check FAILED: $*" >&2; exit 1; }

step "build the wheel from a clean tree (.ci/build_wheel.sh) and install it without extras"
wheel="$(PYTHON="$full/bin/python" bash .ci/build_wheel.sh "$work/dist" | tail -1)"
python3 -m venv "$work/bare"
bare="$work/bare/bin"
quiet "$bare/pip" install -q "$wheel"
cd "$work"  # never the repository: its echodrive/ folder would shadow the install

step "the desk's packages are not importable"
"$bare/python" - <<'EOF' || fail "a desk package is importable in the bare venv"
import importlib.util
desk = ("torch", "pygame", "numba", "gymnasium", "onnx", "matplotlib", "ray")
present = [m for m in desk if importlib.util.find_spec(m) is not None]
assert not present, f"importable in the bare venv: {present}"
EOF

step "--version, --help and bare echodrive"
version="$("$bare/echodrive" --version)" || fail "echodrive --version exited $?"
echo "$version"
grep -q "extras this install can use: none (the bare install)" <<<"$version" \
    || fail "--version does not say this is the bare install"
"$bare/echodrive" --help >"$work/help.txt" || fail "echodrive --help exited $?"
rc=0
"$bare/echodrive" >"$work/bare-help.txt" || rc=$?
[[ "$rc" == 2 ]] || fail "bare echodrive exited $rc, expected 2 (help, no command)"
cmp -s "$work/help.txt" "$work/bare-help.txt" || fail "bare echodrive does not print the help"

step "every subcommand's --help"
# The command list comes from the installed package itself, so a new command is checked too.
mapfile -t commands < <("$bare/python" - <<'EOF'
from echodrive import cli
for name, module in cli.COMMANDS.items():
    if cli._optional_module(module) is not None:
        print(name)
print("telemetry summarize")
print("bench")
for name, module in cli.BENCH_MODULES.items():
    if cli._optional_module(module) is not None:
        print(f"bench {name}")
EOF
)
for command in "${commands[@]}"; do
    # shellcheck disable=SC2086  # "bench runtime" is two words
    out="$("$bare/echodrive" $command --help)" || fail "echodrive $command --help exited $?"
    grep -q "^usage: echodrive $command" <<<"$out" || fail "echodrive $command --help: no usage line"
    [[ "$command" == *" "* ]] || grep -qE "^ +$command( |$)" "$work/help.txt" \
        || fail "echodrive --help does not list $command"
done
echo "${#commands[@]} commands explain themselves"

step "a command that needs an extra refuses in one line"
rc=0
"$bare/echodrive" train --algo q-learning --iterations 2 --out "$work/no-run" 2>"$work/err.txt" || rc=$?
[[ "$rc" == 2 && "$(wc -l <"$work/err.txt")" == 1 ]] || fail "train on the bare install: exit $rc, $(cat "$work/err.txt")"
grep -q "pip install 'echodrive\[train\]'" "$work/err.txt" || fail "train does not name its extra"
[[ ! -e "$work/no-run" ]] || fail "train wrote its run folder before refusing"
cat "$work/err.txt"

step "train and export an ONNX and a Q-table model with the full venv"
for algo in mlp-sarsa q-learning; do
    "$full/bin/echodrive" train --algo "$algo" --iterations 20 --seed 0 --out "$work/run-$algo" \
        --no-progress >/dev/null || fail "train $algo (full venv)"
    "$full/bin/echodrive" export "$work/run-$algo" --out "$work/model-$algo" >/dev/null \
        || fail "export $algo (full venv)"
done
models=("$work/model-mlp-sarsa/policy.onnx" "$work/model-q-learning/qtable.npz")

figures=()
for model in "${models[@]}"; do
    name="$(basename "$model")"
    step "echodrive run $name for 3 s against the emulator"
    start_emulator || fail "the emulator did not start"
    timeout 60 "$bare/echodrive" run --model "$model" --link "$link" --duration 3 \
        --telemetry "$work/$name.jsonl" --summary "$work/$name.json" 2>"$work/run.log" \
        || fail "echodrive run $name exited $?: $(tail -5 "$work/run.log")"
    stop_emulator
    figure="$("$bare/python" - "$work/$name.json" "$name" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
assert s["stop_reason"] == "duration" and s["cycles"] > 0 and s["error"] is None, s
print(f'{sys.argv[2]}: {s["cycles"]} cycles in {s["duration_s"]:.1f} s, '
      f'{s["frames_lost"]} frames lost, {s["frames_faulted"]} faulted, exit 0')
EOF
)" || fail "the summary of $name is not a clean run"
    echo "$figure"
    figures+=("$figure")
    "$bare/echodrive" telemetry summarize "$work/$name.jsonl" >"$work/summary.txt" \
        || fail "telemetry summarize $name"
    grep -q "cycles" "$work/summary.txt" || fail "telemetry summarize printed no cycles"
done
head -3 "$work/summary.txt"
rc=0
"$bare/echodrive" telemetry summarize "$work/qtable.npz.jsonl" --plot "$work/p.png" \
    >/dev/null 2>"$work/err.txt" || rc=$?
[[ "$rc" == 2 ]] && grep -q "matplotlib" "$work/err.txt" || fail "--plot without matplotlib: exit $rc"

step "--mcap, telemetry convert and --web refuse in one line without their extras"
for cmd in "run --model ${models[1]} --link serial:/dev/null --mcap $work/no.mcap" \
    "telemetry convert $work/qtable.npz.jsonl $work/no.mcap" \
    "run --model ${models[1]} --link serial:/dev/null --web 8080"; do
    rc=0
    # shellcheck disable=SC2086  # the words of a command line
    "$bare/echodrive" $cmd >/dev/null 2>"$work/err.txt" || rc=$?
    [[ "$rc" == 2 && "$(wc -l <"$work/err.txt")" == 1 ]] || fail "$cmd: exit $rc, $(cat "$work/err.txt")"
    grep -qE "pip install 'echodrive\[(mcap|web)\]'" "$work/err.txt" || fail "$cmd does not name its extra"
    [[ ! -e "$work/no.mcap" ]] || fail "$cmd wrote $work/no.mcap before refusing"
done

step "bench runtime with the two files"
"$bare/echodrive" bench runtime --model "${models[0]}" --table "${models[1]}" --calls 2000 \
    --warmup 200 --json >"$work/bench.json" || fail "bench runtime exited $?"
"$bare/python" - "$work/bench.json" <<'EOF' || fail "bench runtime's JSON"
import json, sys
r = json.load(open(sys.argv[1]))
assert r["torch_imported"] is False and r["loop"].startswith("skipped"), r
print(f'bench runtime: onnx act p99 {r["onnx_act_us_p99"]} us, table act p99 '
      f'{r["table_act_us_p99"]} us, load {r["load_s"]} s')
EOF

packages="$("$bare/pip" list --format=freeze 2>/dev/null | grep -vc -E '^(pip|setuptools|echodrive)==')"
size="$(du -sm "$work/bare/lib" | cut -f1)"
echo "bare install check passed in $((SECONDS - t0)) s: $(basename "$wheel"), $packages dependencies, ${size} MiB"
for figure in "${figures[@]}"; do echo "  $figure"; done
