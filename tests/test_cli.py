"""The ``echodrive`` command line as a user meets it: the listing, --version, and bad input.

The car's bare install is simulated: a ``sitecustomize`` on PYTHONPATH makes
the desk's packages (torch, pygame, gymnasium, numba, onnx, matplotlib, ...)
unimportable in the child process, as they are after ``pip install echodrive``
(CI also checks a real bare venv: .ci/bare_install_check.sh). Every command
must still list and explain itself there, and one that needs an extra must
say which and refuse before it writes anything.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
from pathlib import Path

import pytest

from echodrive import cli
from echodrive.testing.cli import run_cli

#: What the car's bare install lacks (the distributions of the extras).
DESK_MODULES = ("torch", "onnx", "onnxscript", "pygame", "gymnasium", "numba", "matplotlib",
                "tqdm", "ray", "pytest", "hypothesis", "selenium", "mcap", "mcap_ros2",
                "websockets")  # fmt: skip

BLOCKER = f"""
import importlib.abc, sys

class _Bare(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in {DESK_MODULES!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None

sys.meta_path.insert(0, _Bare())
"""


@pytest.fixture(scope="module")
def bare(tmp_path_factory) -> dict[str, str]:
    """The environment of a child process that sees a bare install."""
    folder = tmp_path_factory.mktemp("bare-site")
    (folder / "sitecustomize.py").write_text(BLOCKER)
    path = os.environ.get("PYTHONPATH")
    return {"PYTHONPATH": str(folder) + (os.pathsep + path if path else "")}


def _listing(out: str) -> dict[str, str]:
    """``echodrive --help``'s command listing: name -> its help text (joined lines)."""
    rows: dict[str, str] = {}
    block = out.split("positional arguments:")[1].split("options:")[0]
    name = None
    for line in block.splitlines()[2:]:
        if line.startswith("    ") and not line.startswith("     "):
            name, _, text = line.strip().partition(" ")
            rows[name] = text.strip()
        elif name and line.strip():
            rows[name] += " " + line.strip()
    return rows


def test_the_blocker_really_makes_a_bare_install(bare):
    out = run_cli("--version", env=bare, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "extras this install can use: none (the bare install)" in out.stdout
    assert "pip install 'echodrive[sim]'" in out.stdout


def test_version_names_the_version_and_the_usable_extras():
    out = run_cli("--version", timeout=120)
    assert out.returncode == 0, out.stderr
    first, usable = out.stdout.splitlines()[:2]
    assert first.startswith(f"echodrive {cli.__version__} (Python ")
    assert {"sim", "train"} <= set(usable.split(": ")[1].split(", "))  # the dev install


@pytest.mark.parametrize("args", [["--help"], []], ids=["--help", "bare echodrive"])
def test_a_bare_install_lists_every_command_and_marks_those_needing_an_extra(bare, args):
    out = run_cli(*args, env=bare, timeout=120)
    assert out.returncode == (0 if args else 2), out.stderr
    assert "Traceback" not in out.stderr
    rows = _listing(out.stdout)
    installed = {c for c, m in cli.COMMANDS.items() if cli._optional_module(m) is not None}
    assert installed | {"bench"} <= set(rows)
    for command in installed:
        extra = cli.NEEDS_EXTRA.get(command)
        marked = f"[needs echodrive[{extra}]]" in rows[command]
        assert marked == (extra is not None), (command, rows[command])
    assert "[needs" not in rows["run"] + rows["telemetry"]


def _subcommands() -> list[list[str]]:
    commands = [[c] for c, m in cli.COMMANDS.items() if cli._optional_module(m) is not None]
    benches = [["bench", b] for b, m in cli.BENCH_MODULES.items() if cli._optional_module(m)]
    return [*commands, ["telemetry", "summarize"], ["bench"], *benches]


@pytest.mark.parametrize("command", _subcommands(), ids=" ".join)
def test_each_command_explains_itself_on_a_bare_install(bare, command):
    out = run_cli(*command, "--help", env=bare, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f"usage: echodrive {' '.join(command)}")
    needs = cli.NEEDS_EXTRA if len(command) == 1 else cli.BENCH_NEEDS_EXTRA
    extra = needs.get(command[-1]) if command[0] != "telemetry" else None
    if extra is not None:
        assert f"pip install 'echodrive[{extra}]'" in " ".join(out.stdout.split())


@pytest.mark.parametrize(
    ("args", "extra"),
    [
        (["train", "--algo", "q-learning", "--iterations", "2", "--out", "{tmp}/run"], "train"),
        (["sim", "--screenshot", "{tmp}/x.png"], "sim"),
        (["emulate", "--summary", "{tmp}/emu.json"], "sim"),
        (["bench", "sim", "--json"], "sim"),
        (["bench", "runtime", "--json"], "train"),
    ],
    ids=lambda v: v if isinstance(v, str) else " ".join(v[:2]),
)
def test_a_command_needing_an_extra_refuses_in_one_line_and_writes_nothing(
    bare, tmp_path, args, extra
):
    out = run_cli(*(a.format(tmp=tmp_path) for a in args), env=bare, timeout=120)
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    (line,) = out.stderr.strip().splitlines()
    assert line.startswith("echodrive: error: ") and f"pip install 'echodrive[{extra}]'" in line
    assert list(tmp_path.iterdir()) == []


def test_every_extra_named_exists_and_every_command_with_one_is_a_command():
    extras = cli.extras_requirements()
    assert extras is not None, "echodrive is not installed (pip install -e .)"
    assert set(cli.NEEDS_EXTRA.values()) | set(cli.BENCH_NEEDS_EXTRA.values()) <= set(extras)
    assert set(cli.NEEDS_EXTRA) <= set(cli.COMMANDS)
    assert set(cli.BENCH_NEEDS_EXTRA) <= set(cli.BENCH_MODULES)
    assert cli.extra_providing("torch.nn") == "train" and cli.extra_providing("numba") == "sim"
    assert cli.extra_providing("echodrive.nothing") is None


# -- bad input ---------------------------------------------------------------------------


def _usage_error(out: subprocess.CompletedProcess, command: str, *needles: str) -> str:
    assert out.returncode == 2, out.stderr
    assert "Traceback" not in out.stderr
    assert out.stderr.startswith(f"usage: echodrive {command} ")
    last = out.stderr.strip().splitlines()[-1]
    assert last.startswith(f"echodrive {command}: error: ")
    for needle in needles:
        assert needle in last, last
    return last


def test_an_unknown_option_prints_the_commands_usage_not_the_top_level_one(tmp_path):
    out = run_cli("train", "--episodes", "300", "--out", tmp_path / "r", timeout=120)
    _usage_error(out, "train", "unrecognized arguments: --episodes 300")
    nested = run_cli("telemetry", "summarize", "t.jsonl", "--bogus", timeout=120)
    _usage_error(nested, "telemetry summarize", "--bogus")
    typo = run_cli("run", "--model", "m.onnx", "--link", "serial:/dev/null", "--duraton", "5")
    _usage_error(typo, "run", "--duraton 5 (did you mean --duration?)")


def test_a_backwards_seed_range_says_so():
    out = run_cli("evaluate", "--policy", "rule", "--seeds", "5-1", timeout=120)
    _usage_error(out, "evaluate", "5-1 is backwards", "write 1-5")


def test_algo_lists_its_choices(tmp_path):
    out = run_cli("train", "--algo", "dqn", "--iterations", "1", "--out", tmp_path / "r")
    _usage_error(out, "train", "invalid choice: 'dqn'", "'q-learning'", "'mlp-sarsa'")
    assert "--algo {q-learning,sarsa,mlp-sarsa}" in run_cli("train", "--help").stdout


def test_train_and_evaluate_describe_themselves():
    for command, phrase in (("train", "write a run folder"), ("evaluate", "held-out seeds")):
        help_text = " ".join(run_cli(command, "--help", timeout=120).stdout.split())
        usage_end = help_text.index("options:")
        assert phrase in help_text[:usage_end], command


def _parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ("echodrive",)):
    """Every (sub)parser below ``parser``: (command path, parser, its help in the listing)."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            listed = {choice.dest: choice.help for choice in action._choices_actions}
            for name, sub in action.choices.items():
                yield (*path, name), sub, listed.get(name)
                yield from _parsers(sub, (*path, name))


def test_every_command_and_every_option_has_help():
    commands = list(_parsers(cli.build_parser()))
    assert {("echodrive", "quickstart"), ("echodrive", "bench", "runtime")} <= {
        path for path, _, _ in commands
    }
    for path, parser, listed in commands:
        assert (listed or "").strip(), f"{' '.join(path)}: no help in the listing"
        assert (parser.description or "").strip(), f"{' '.join(path)}: no description"
        for action in parser._actions:
            if isinstance(action, argparse._HelpAction | argparse._SubParsersAction):
                continue
            name = "/".join(action.option_strings) or action.dest
            assert (action.help or "").strip(), f"{' '.join(path)} {name}: no help"


@pytest.mark.parametrize("command", ["hil", "quickstart", "emulate"])
def test_the_whole_loop_commands_describe_themselves(command):
    (parser,) = [p for path, p, _ in _parsers(cli.build_parser(command)) if path[-1] == command]
    assert len((parser.description or "").split()) >= 20, parser.description


def test_quickstart_help_names_every_file_the_readme_says_it_writes():
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    table = readme.split("| under `runs/quickstart/` |")[1].split("\n\n")[0]
    written = re.findall(r"^\| ([^|]*) \|", table, flags=re.MULTILINE)  # first cells
    names = [n for cell in written for n in re.findall(r"`([^`]+)`", cell)]
    assert "model/policy.onnx" in names and "plots/mlp_loss.png" in names
    out = run_cli("quickstart", "--help", timeout=120)
    assert out.returncode == 0, out.stderr
    for name in names:
        assert name in out.stdout, name
    assert "(default runs/quickstart)" in " ".join(out.stdout.split())


def test_quickstart_help_keeps_its_list_and_wraps_the_bare_install_note(bare):
    out = run_cli("quickstart", "--help", env={**bare, "COLUMNS": "80"}, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "\n  model/policy.onnx          the exported model" in out.stdout
    assert "pip install 'echodrive[train]'" in " ".join(out.stdout.split())
    assert max(len(line) for line in out.stdout.splitlines()) <= 80


def test_a_missing_module_of_an_extra_is_one_line_naming_the_extra(monkeypatch, capsys):
    import echodrive.deploy.cli

    def needs_matplotlib(args):
        raise ModuleNotFoundError("No module named 'matplotlib'", name="matplotlib")

    monkeypatch.setattr(echodrive.deploy.cli, "summarize_command", needs_matplotlib)
    assert cli.main(["telemetry", "summarize", "t.jsonl"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "echodrive: error: this needs matplotlib, part of the 'train' extra: "
        "pip install 'echodrive[train]'"
    )

    def bug(args):
        raise ModuleNotFoundError("No module named 'echodrive.nothing'", name="echodrive.nothing")

    monkeypatch.setattr(echodrive.deploy.cli, "summarize_command", bug)
    with pytest.raises(ModuleNotFoundError):  # a bug keeps its traceback
        cli.main(["telemetry", "summarize", "t.jsonl"])


def _tiny_table(path: Path) -> Path:
    """A valid ``qtable.npz`` (seeded values) by the exporter's own writer."""
    import numpy as np

    from echodrive.deploy.discretize import DEFAULT_BIN_EDGES_M, num_states
    from echodrive.deploy.model_format import make_metadata
    from echodrive.train.model_writers import make_qtable, qtable_npz_bytes

    edges = np.array(DEFAULT_BIN_EDGES_M, dtype=np.float32)
    q = np.random.default_rng(0).normal(size=(num_states(edges), 4))
    meta = make_metadata(algorithm="sarsa", iterations=1, seed=0, scenario="urban",
                         scenario_hash="0" * 64)  # fmt: skip
    path.write_bytes(qtable_npz_bytes(make_qtable(q, edges, meta)))
    return path


def test_bench_runtime_on_a_bare_install_times_the_model_it_is_given(bare, tmp_path):
    refused = run_cli("bench", "runtime", "--json", env=bare, timeout=120)
    assert refused.returncode == 2, refused.stderr
    (line,) = refused.stderr.strip().splitlines()
    assert "--model policy.onnx" in line and "--table qtable.npz" in line
    table = _tiny_table(tmp_path / "qtable.npz")
    out = run_cli("bench", "runtime", "--table", table, "--calls", "500", "--warmup", "50",
                  "--json", env=bare, timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["table_act_us_p99"] > 0 and result["torch_imported"] is False
    assert "onnx_act_us_p99" not in result and "echodrive[train]" in result["skipped"][0]
    assert result["loop"].startswith("skipped: ") and "echodrive[sim]" in result["loop"]
