"""The car's onnxruntime range is the one checked on the Pi's cores.

pyproject.toml pins onnxruntime to a range whose ends .ci/arm64_check.sh
drove on a Cortex-A53 and a Cortex-A72 (qemu-user, Bookworm's arm64 Python);
docs/raspberry-pi.md section 9 holds that check's output. A range moved
without a new check, or a check whose output no longer shows both ends on
both cores, fails here.
"""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
CORES = ("cortex-a53", "cortex-a72")


def onnxruntime_range() -> tuple[str, set[str], str]:
    """pyproject's onnxruntime spec: (lowest, releases left out, the bound above)."""
    text = (ROOT / "pyproject.toml").read_text()
    match = re.search(r'"onnxruntime>=([\d.]+)((?:,!=[\d.]+)*),<([\d.]+)"', text)
    assert match, "pyproject.toml: onnxruntime needs a range, >=LOW[,!=BAD...],<HIGH"
    return match.group(1), set(re.findall(r"!=([\d.]+)", match.group(2))), match.group(3)


def arm64_results() -> tuple[set[tuple[str, str]], set[tuple[str, str]]]:
    """The (release, core) pairs that drove, and those that failed, in section 9's output."""
    section = (ROOT / "docs" / "raspberry-pi.md").read_text().split("## 9. ")[1]
    blocks = re.findall(r"```\n(arm64 check (?:passed|FAILED).*?)```", section, re.S)
    assert blocks, "docs/raspberry-pi.md section 9 holds no arm64 check output"
    text = "\n".join(blocks)
    drove = set(re.findall(r"onnxruntime ([\d.]+) on ([\w-]+): import ok .*drove 100 cycles", text))
    failed = set(re.findall(r"onnxruntime ([\d.]+) on ([\w-]+): FAILED", text))
    return drove, failed


def _release(version: str) -> tuple[int, ...]:
    """``1.22`` and ``1.22.0`` alike: (1, 22)."""
    parts = [int(p) for p in version.split(".")]
    while len(parts) > 1 and parts[-1] == 0:
        parts.pop()
    return tuple(parts)


def test_the_range_is_what_drove_on_both_cores_and_leaves_out_what_did_not():
    low, left_out, high = onnxruntime_range()
    drove, failed = arm64_results()
    for cpu in CORES:  # the lowest release allowed drove on both cores
        assert any(_release(v) == _release(low) and c == cpu for v, c in drove), (low, cpu)
    newest = max((v for v, _ in drove), key=_release)
    assert all((newest, cpu) in drove for cpu in CORES)
    assert _release(newest) < _release(high), (newest, high)  # nothing above what was checked
    bad = {v for v, _ in failed}
    inside = {v for v in bad if _release(low) <= _release(v) < _release(high)}
    assert inside == left_out, (inside, left_out)  # every failure in the range is excluded
    assert not any(v in bad for v, _ in drove if v not in left_out)
