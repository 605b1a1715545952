"""Progress in a log: periodic one-line reports with rate and ETA, nothing for quick loops."""

from __future__ import annotations

import io

import pytest

from merg3r_flow.progress import LogProgress, format_duration, log_interval, progress_line


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_format_duration() -> None:
    assert format_duration(42.4) == "42 s"
    assert format_duration(185) == "3 m 05 s"
    assert format_duration(7620) == "2 h 07 m"


def test_progress_line_has_rate_and_eta() -> None:
    line = progress_line("match", 1200, 4950, 31.5, "pairs")
    assert line == "  match: 1,200/4,950 pairs (24%), 38.1/s, ETA 1 m 38 s"
    slow = progress_line("infer", 1, 4, 20.0, "")
    assert slow == "  infer: 1/4 (25%), 20 s each, ETA 1 m 00 s"
    assert progress_line("x", 4, 4, 8.0, "").endswith("done in 8 s")


def test_log_progress_writes_every_interval_and_a_last_line() -> None:
    out, clock = io.StringIO(), Clock()
    report = LogProgress("bundle adjustment", 300, out, 10.0, "steps", clock=clock)
    for step in range(1, 301):
        clock.now = step * 0.1  # 30 s in all
        report(step, 300)
    report.finish()
    lines = out.getvalue().splitlines()
    assert len(lines) == 3  # at 10 s, at 20 s, and the end
    assert lines[0].startswith("  bundle adjustment: 100/300 steps (33%)")
    assert lines[-1].endswith("done in 30 s")


def test_a_quick_loop_prints_nothing() -> None:
    out, clock = io.StringIO(), Clock()
    report = LogProgress("features", 10, out, 10.0, clock=clock)
    for i in range(1, 11):
        clock.now = i * 0.1
        report(i, 10)
    report.finish()
    assert out.getvalue() == ""


@pytest.mark.parametrize(("value", "expected"), [("", 10.0), ("2.5", 2.5), ("0", 0.0), ("x", 10.0)])
def test_interval_from_the_environment(monkeypatch, value: str, expected: float) -> None:
    monkeypatch.setenv("MERG3R_PROGRESS_SECONDS", value)
    assert log_interval() == expected
