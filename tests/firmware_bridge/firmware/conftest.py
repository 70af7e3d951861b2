"""Fixtures of the firmware tests (the helpers themselves are in fil_helpers.py)."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from fil_helpers import Bench


@pytest.fixture
def armed_fil() -> Iterator[Bench]:
    """The harness with the normal firmware and a host on its pty that armed the device."""
    bench = Bench()
    bench.open_host()
    yield bench
    bench.close()
