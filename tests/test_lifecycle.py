"""The one process lifecycle (radio/lifecycle.py): every way out closes what was opened, last
first; bad input is one `error:` line and exit 2; a Shutdown is a normal end unless the
process says otherwise."""
from __future__ import annotations

import signal
from contextlib import ExitStack

import pytest

from radio.lifecycle import Shutdown, run_process
from radio.session import SessionError


@pytest.fixture(autouse=True)
def _restore_signals():
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for s, h in old.items():
        signal.signal(s, h)


def _work(closed: list[str], end: BaseException | int | None):
    def work(closing: ExitStack) -> int | None:
        closing.callback(closed.append, "node")
        closing.callback(closed.append, "sink")
        if isinstance(end, BaseException):
            raise end
        return end
    return work


@pytest.mark.parametrize("end,code", [(None, 0), (3, 3), (Shutdown("SIGTERM"), 0), (ValueError("--x 1 is invalid"), 2),
                                      (SessionError("cannot open"), 2)])
def test_every_way_out_closes_last_opened_first(end, code, capsys) -> None:
    closed: list[str] = []
    assert run_process("world", 0, _work(closed, end)) == code
    assert closed == ["sink", "node"]
    err = capsys.readouterr().err
    assert err == (f"error: {end}\n" if code == 2 else "")


def test_a_process_may_say_what_a_shutdown_means() -> None:
    closed: list[str] = []
    assert run_process("coordinator", 0, _work(closed, Shutdown("exit")), on_shutdown=lambda s: 130) == 130
    assert closed == ["sink", "node"]


def test_an_error_outside_the_listed_ones_is_not_swallowed() -> None:
    closed: list[str] = []
    with pytest.raises(OSError):
        run_process("world", 0, _work(closed, OSError("disk full")))
    assert closed == ["sink", "node"]
    assert run_process("recorder", 0, _work([], OSError("disk full")), errors=(OSError,)) == 2


def test_a_second_signal_does_not_cut_the_cleanup_the_first_started() -> None:
    """A burst of SIGTERMs (PR_SET_PDEATHSIG repeats as a killed launcher's threads exit) is one Shutdown."""
    import os

    closed: list[str] = []

    def work(closing: ExitStack) -> None:
        def close_sink() -> None:
            os.kill(os.getpid(), signal.SIGTERM)  # the handler runs here, inside the cleanup
            closed.append("sink")
        closing.callback(closed.append, "node")
        closing.callback(close_sink)
        os.kill(os.getpid(), signal.SIGTERM)

    assert run_process("recorder", 0, work) == 0
    assert closed == ["sink", "node"]


def test_no_signal_cuts_the_cleanup_of_a_process_that_ended_by_itself() -> None:
    """A run that ended normally is closing when SIGTERM comes (the launcher stops its fleet): the
    signal must not raise Shutdown out of the cleanup (a traceback, exit 1, a half-closed file)."""
    import os

    closed: list[str] = []

    def work(closing: ExitStack) -> int:
        def close_sink() -> None:
            os.kill(os.getpid(), signal.SIGTERM)
            closed.append("sink")
        closing.callback(closed.append, "node")
        closing.callback(close_sink)
        return 0

    assert run_process("world", 0, work) == 0
    assert closed == ["sink", "node"]


def test_a_signal_inside_a_guard_against_garbage_still_stops_the_process() -> None:
    """SIGTERM lands wherever the main thread is: inside the wire's decoder, whose `except Exception`
    turns anything msgpack raises into a counted drop, it must still end the process (the world once
    took a SIGTERM there for a malformed act, and ran on after its launcher died)."""
    import os

    from radio import wire

    class Boom:  # msgpack calls its hook mid-decode: the signal's handler runs there
        def __call__(self, pairs):
            os.kill(os.getpid(), signal.SIGTERM)
            return dict(pairs)

    def work(closing: ExitStack) -> None:
        data = wire.encode("act", 1, {"rover": 0}, "rover/0")
        msgpack_unpackb = wire.msgpack.unpackb
        wire.msgpack.unpackb = lambda d, **kw: msgpack_unpackb(d, object_pairs_hook=Boom(), **kw)
        try:
            with pytest.raises(Shutdown):
                wire.decode_header(data)
        finally:
            wire.msgpack.unpackb = msgpack_unpackb

    assert run_process("world", 0, work) == 0
