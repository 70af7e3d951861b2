"""``echodrive bench dashboard`` through the real CLI, with a tiny budget: it runs the loop
without and with a page and prints the figures its goals are judged by."""

from __future__ import annotations

import json

from echodrive.testing.cli import run_cli


def test_bench_dashboard_prints_the_loop_with_and_without_a_page(synthetic_onnx):
    out = run_cli("bench", "dashboard", "--model", synthetic_onnx, "--steps", 3000, "--repeats", 1,
                  "--json", timeout=600)  # fmt: skip
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["bench"] == "dashboard" and result["steps"] == 3000
    for kind in ("without_page", "with_page"):
        (run,) = result["runs"][kind]
        assert run["cycle_latency_us_p99"] > 0 and run["rss_mb"] > 0
    assert result["page_updates_per_s"] > 0
    assert result["rss_mb_with_page"] == result["runs"]["with_page"][0]["rss_mb"]
