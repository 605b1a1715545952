"""merg3r_flow.interrupts: a received Ctrl-C is remembered even when its KeyboardInterrupt is
swallowed, and the CLI then exits 130."""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator

import pytest
import typer

from merg3r_flow import interrupts


@pytest.fixture()
def handlers() -> Iterator[None]:
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    signal.signal(signal.SIGINT, signal.default_int_handler)  # also where pytest runs in the
    interrupts.reset()  # background of a shell, which starts it with SIGINT ignored
    interrupts.install()
    try:
        yield
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)
        interrupts.reset()


def _swallowed(sig: int = signal.SIGINT) -> None:
    with contextlib.suppress(KeyboardInterrupt):
        signal.raise_signal(sig)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_swallowed_signal_is_raised_again_at_the_next_check(handlers: None, sig: int) -> None:
    interrupts.check()  # nothing received yet
    _swallowed(sig)
    assert interrupts.received()
    with pytest.raises(KeyboardInterrupt):
        interrupts.check()
    interrupts.reset()
    interrupts.check()


def test_an_ignored_sigint_stays_ignored() -> None:
    saved = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    try:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a shell's background job, nohup
        interrupts.install()
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
        assert signal.getsignal(signal.SIGTERM) is interrupts.on_signal
    finally:
        signal.signal(signal.SIGINT, saved[0])
        signal.signal(signal.SIGTERM, saved[1])


def test_the_cli_exits_130_when_a_command_swallowed_an_interrupt(
    handlers: None, capsys: pytest.CaptureFixture[str]
) -> None:
    from merg3r_flow.cli.app import run_cli

    app = typer.Typer()

    @app.command()
    def work() -> None:
        _swallowed()

    @app.command()
    def other() -> None:
        pass

    assert run_cli(app, ["work"]) == 130
    assert "interrupted: " in capsys.readouterr().err
    assert run_cli(app, ["other"]) == 0  # each command starts with nothing received
