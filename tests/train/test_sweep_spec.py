"""``echodrive sweep`` specs: flags, TOML and sweep.json, checked before Ray starts (no Ray here)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from echodrive.cli import build_parser
from echodrive.errors import ConfigError
from echodrive.testing.cli import run_cli
from echodrive.testing.imports import heavy_modules_after
from echodrive.train.sweep.cli import resolve
from echodrive.train.sweep.spec import EXAMPLE_TOML, SPEC_FILE, build, raw_from_json

BASE = ["sweep", "--algo", "q-learning", "--iterations", "10"]
MANY_EDGES = "/".join(f"{0.1 * i:.1f}" for i in range(1, 31))


def _resolve(tmp_path: Path, *args: str):
    argv = [*BASE, "--out", str(tmp_path / "sweep"), *args]
    return resolve(build_parser("sweep").parse_args(argv))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--grid", "lerning_rate=0.1"], "'lerning_rate' is not a hyperparameter of q-learning (did you mean learning_rate?)"),
        (["--grid", "learning_rate=0.1,abc"], "--grid learning_rate=0.1,abc: learning_rate takes a number, got 'abc'"),
        (["--grid", "learning_rate=0.1,1.5"], "learning_rate must be in [0, 1], got 1.5"),
        (["--grid", "learning_rate"], "--grid 'learning_rate': expected NAME=V1,V2"),
        (["--grid", "epsilon.start=0.1,0.1"], "give distinct values"),
        (["--grid", "num_envs=8,2.5"], "num_envs takes an integer, got '2.5'"),
        (["--grid", "bin_edges_m=0.8/0.3"], "strictly ascending"),
        (["--grid", "seed=1,2"], "training seeds are given with --seeds"),
        (["--sample", "discount=loguniform:0:0.9"], "loguniform needs LOW > 0"),
        (["--sample", "discount=uniform:0.9:0.5"], "LOW must be below HIGH"),
        (["--sample", "discount=gaussian:0:1"], "'gaussian' is not a distribution for discount"),
        (["--sample", "num_envs=uniform:8:64"], "'uniform' is not a distribution for num_envs"),
        (["--sample", "discount=uniform:0.5:1.5"], "discount must be in [0, 1], got 1.5"),
        (["--grid", "discount=0.9", "--sample", "discount=uniform:0.5:0.9"], "discount is both in the grid and sampled"),
        (["--seeds", "3-1"], "--seeds: '3-1' is not A-B, A,B,C or A"),
        (["--eval-seeds", "x"], "--eval-seeds: 'x' is not A-B"),
        (["--metric", "speed"], "--metric: unknown metric 'speed'"),
        (["--metric", "collisions_per_km", "--no-free-drive"], "comes from the continuing drives"),
        (["--address", "auto", "--num-cpus", "2"], "--num-cpus sizes a local Ray"),
        (["--scenario", "moon"], "--scenario: unknown scenario 'moon'"),
        (["--max-concurrent", "0"], "--max-concurrent: expected an integer >= 1, got 0"),
    ],
)  # fmt: skip
def test_bad_flags_name_what_is_wrong(tmp_path, args, message):
    with pytest.raises(ConfigError) as err:
        _resolve(tmp_path, *args)
    assert message in str(err.value)
    assert not (tmp_path / "sweep").exists()


def test_combinations_are_checked_together():
    argv = [*BASE, "--out", "x", "--grid", "batch_size=64,2048", "buffer_size=1000,10000"]
    argv[2] = "mlp-sarsa"
    with pytest.raises(ConfigError, match="grid combination batch_size=2048 buffer_size=1000"):
        resolve(build_parser("sweep").parse_args(argv))


def test_torch_threads_stay_at_one_per_trial(tmp_path):
    argv = ["sweep", "--algo", "mlp-sarsa", "--iterations", "5", "--out", str(tmp_path)]
    with pytest.raises(ConfigError, match="torch_threads cannot be swept"):
        resolve(build_parser("sweep").parse_args([*argv, "--grid", "torch_threads=1,2"]))


def test_bad_spec_exits_2_with_one_line_before_anything_starts(tmp_path):
    out = tmp_path / "sweep"
    proc = run_cli(*BASE, "--grid", "learning_rate=0.1,nope", "--out", out)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "echodrive: error: --grid learning_rate=0.1,nope: learning_rate takes a number, got 'nope'"
    ]
    assert not out.exists()


def test_checking_a_spec_loads_no_ray(tmp_path):
    code = (
        "from echodrive.cli import build_parser\n"
        "from echodrive.train.sweep.cli import resolve\n"
        f"argv = {[*BASE, '--out', str(tmp_path / 's'), '--sample', 'discount=uniform:0.8:0.99']!r}\n"
        "resolve(build_parser('sweep').parse_args(argv))\n"
    )
    assert "ray" not in heavy_modules_after(code)


def test_typed_values_and_the_trial_count(tmp_path):
    spec, settings, resumed = _resolve(
        tmp_path,
        "--seeds", "0-2",
        "--grid", f"bin_edges_m=0.3/0.8/1.6,{MANY_EDGES}", "epsilon.decay_episodes=100,300",
        "--sample", "discount=uniform:0.8:0.99", "num_envs=lograndint:8:128",
        "--num-samples", "5", "--max-concurrent", "2",
    )  # fmt: skip
    assert not resumed and settings.max_concurrent == 2 and settings.address is None
    grid = dict(spec.grid)
    assert grid["bin_edges_m"][0] == (0.3, 0.8, 1.6) and len(grid["bin_edges_m"][1]) == 30
    assert grid["epsilon.decay_episodes"] == (100, 300)
    sample = dict(spec.sample)
    assert sample["num_envs"].args == (8, 128) and sample["num_envs"].log_scale
    assert spec.seeds == (0, 1, 2) and spec.num_trials == 5 * 3 * 2 * 2
    assert spec.swept == ("bin_edges_m", "epsilon.decay_episodes", "discount", "num_envs")


def test_the_example_spec_loads_and_flags_override_it(tmp_path, capsys):
    proc = run_cli("sweep", "--example")
    assert proc.returncode == 0 and proc.stdout == EXAMPLE_TOML
    path = tmp_path / "spec.toml"
    path.write_text(EXAMPLE_TOML)
    argv = ["sweep", str(path), "--iterations", "12", "--out", str(tmp_path / "o")]
    spec, _, _ = resolve(build_parser("sweep").parse_args(argv))
    assert (spec.algo, spec.iterations, spec.seeds) == ("mlp-sarsa", 12, (0, 1, 2))
    assert dict(spec.grid) == {"hidden": (128, 256)}
    assert [n for n, _ in spec.sample] == ["learning_rate", "epsilon.decay_episodes"]
    assert spec.num_trials == 4 * 2 * 3 and spec.out == (tmp_path / "o").resolve()


@pytest.mark.parametrize(
    ("toml", "message"),
    [
        ('algo = "sarsa"\niterations = 5\nout = "o"\nlearning_rate = 0.1\n', "spec.toml: unknown field 'learning_rate'"),
        ('algo = "sarsa"\niterations = 5\nout = "o"\n[grid]\nlearning_rate = ["a"]\n', "spec.toml: grid.learning_rate: learning_rate takes a number, got 'a'"),
        ('algo = "sarsa"\niterations = 5\nout = "o"\n[grid]\nnum_envs = [8.5]\n', "spec.toml: grid.num_envs: num_envs takes an integer, got 8.5"),
        ('algo = "sarsa"\niterations = "many"\nout = "o"\n', "spec.toml: iterations: expected an integer"),
        ('algo = "sarsa"\niterations = 5\n', "--out is required (or out in the spec file)"),
        ('algo = "sarsa"\niterations = 5\nout = "o"\nseeds = [1, 1]\n', "spec.toml: seeds:"),
        ("algo = \n", "spec.toml: not valid TOML"),
    ],
)  # fmt: skip
def test_bad_toml_names_the_file_and_field(tmp_path, toml, message):
    path = tmp_path / "spec.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError) as err:
        resolve(build_parser("sweep").parse_args(["sweep", str(path)]))
    assert message in str(err.value)


def test_sweep_json_rebuilds_the_same_spec(tmp_path):
    spec, _, _ = _resolve(
        tmp_path, "--seeds", "1,4", "--grid", "bin_edges_m=0.3/0.8/1.6,0.5/1/2",
        "--sample", "epsilon.start=choice:0.05:0.1", "--num-samples", "2", "--no-free-drive",
    )  # fmt: skip
    path = tmp_path / SPEC_FILE
    path.write_text(json.dumps(spec.to_json()))
    again, _ = build({**raw_from_json(path), "out": (str(spec.out), "--out")})
    assert again == spec


def test_resume_keeps_the_saved_spec(tmp_path):
    out = tmp_path / "sweep"
    with pytest.raises(ConfigError, match=r"sweep\.json: missing; there is no sweep to resume"):
        resolve(build_parser("sweep").parse_args(["sweep", "--resume", "--out", str(out)]))
    spec, _, _ = _resolve(tmp_path, "--grid", "learning_rate=0.1,0.2")
    out.mkdir()
    (out / SPEC_FILE).write_text(json.dumps(spec.to_json()))
    with pytest.raises(ConfigError, match="already exists and is not empty; use --resume"):
        _resolve(tmp_path, "--grid", "learning_rate=0.1,0.2")
    argv = ["sweep", "--resume", "--out", str(out), "--max-concurrent", "1"]
    resumed, settings, flag = resolve(build_parser("sweep").parse_args(argv))
    assert flag and resumed == spec and settings.max_concurrent == 1
    same = resolve(build_parser("sweep").parse_args([*BASE, "--grid", "learning_rate=0.1,0.2",
                                                     "--resume", "--out", str(out)]))  # fmt: skip
    assert same[0] == spec
    with pytest.raises(ConfigError, match=r"iterations differs from .*sweep\.json"):
        resolve(build_parser("sweep").parse_args([*argv, "--iterations", "99"]))
