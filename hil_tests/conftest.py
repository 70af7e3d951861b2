"""Whole-loop tests: ``echodrive emulate`` and ``echodrive run`` as two processes.

Models are trained and exported once per session by the project's own
commands on a tiny budget. Give ``--link URL`` (e.g. ``serial:/dev/ttyUSB0``)
to run the loop against a real device instead; tests that need the emulator
(fault injection, comparison with the simulator) then skip, as pyserial's
suite does without a loopback adapter.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from echodrive.testing.models import train_and_export

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def pytest_sessionstart(session):
    from echodrive.testing.warmup import warm_sim_kernels

    warm_sim_kernels()


def pytest_addoption(parser):
    parser.addoption("--link", default=None, help="run the HIL loop against this real link URL")


@pytest.fixture(scope="session")
def real_link(request) -> str | None:
    return request.config.getoption("--link")


@pytest.fixture
def needs_emulator(real_link):
    if real_link is not None:
        pytest.skip("needs the device emulator (fault injection / simulator ground truth)")


@pytest.fixture(scope="session")
def onnx_model(tmp_path_factory) -> Path:
    return train_and_export(tmp_path_factory.mktemp("hil-mlp"), "mlp-sarsa", 60) / "policy.onnx"


@pytest.fixture(scope="session")
def forward_onnx_model(tmp_path_factory) -> Path:
    """A network that always says FORWARD, without a safety shield, written by the
    exporter's own writer: its episodes end on borders and obstacles within a few hundred
    steps, which an episode-parity test needs (the trained models' shield avoids crashes)."""
    import torch

    from echodrive.atomic import atomic_write_bytes
    from echodrive.deploy.model_format import make_metadata
    from echodrive.layout import Action
    from echodrive.sim import get_scenario, scenario_hash
    from echodrive.train.learners.networks import QNetwork
    from echodrive.train.model_writers import onnx_model_bytes

    net = QNetwork(hidden=8)
    with torch.no_grad():
        for param in net.parameters():
            param.zero_()
        net.out.bias[Action.FORWARD] = 1.0
    meta = make_metadata(algorithm="mlp-sarsa", iterations=0, seed=0, scenario="urban",
                         scenario_hash=scenario_hash(get_scenario("urban")))  # fmt: skip
    path = tmp_path_factory.mktemp("hil-forward") / "policy.onnx"
    atomic_write_bytes(path, onnx_model_bytes(net, meta))
    return path


@pytest.fixture(scope="session")
def table_model(tmp_path_factory) -> Path:
    return train_and_export(tmp_path_factory.mktemp("hil-q"), "q-learning", 200) / "qtable.npz"
