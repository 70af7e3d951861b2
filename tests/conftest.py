"""Shared test settings: headless pygame everywhere; the sim's kernels compiled first."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")


def pytest_sessionstart(session):
    from echodrive.testing.warmup import warm_sim_kernels

    warm_sim_kernels()
