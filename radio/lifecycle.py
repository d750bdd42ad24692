"""The one lifecycle of every fleet process (world, rover, coordinator, recorder, router):
its command line (`lunarfleet NAME` or `python -m MODULE`, the same flags), logging,
SIGINT/SIGTERM as `Shutdown`, the process's own work, one clear error line and exit 2 on bad
input or an unreachable session, whatever it opened closed on every way out, and its end
when the launcher that started it dies (`die_with_parent`)."""
from __future__ import annotations

import argparse
import ctypes
import logging
import os
import signal
import sys
from collections.abc import Callable
from contextlib import ExitStack

from . import timeline
from .cli_types import HelpFormatter, OneLineParser
from .session import SessionError

log = logging.getLogger("lunarfleet.lifecycle")

PR_SET_PDEATHSIG = 1  # linux/prctl.h
# exit codes that tell the launcher why a process stopped (2 is bad input or an unusable session)
POLICY_FAILED = 4  # the coordinator: the policy failed at a decision; the run was stopped safely
RECORDING_FAILED = 5  # the recorder: it could not write (a full disk); a restart would fail the same way


class Shutdown(BaseException):
    """Raised in the main thread by SIGINT / SIGTERM (and by a control 'exit'). Not an Exception,
    as KeyboardInterrupt is not: the handler raises it wherever the main thread is, and an
    `except Exception` there (a decoder's guard against garbage, a policy's) must not swallow it —
    the world once took a SIGTERM inside msgpack for a malformed act and never stopped."""


class _Signals:
    """Whether this process has begun to shut down (a Shutdown raised, or its cleanup begun)."""

    down = False


def install_shutdown_handlers() -> None:
    """SIGINT and SIGTERM raise Shutdown, which interrupts a blocking recv() too — once, and never
    once the cleanup has begun (`begin_cleanup`).

    A later signal must not interrupt the cleanup: a launcher killed with SIGKILL sends
    PR_SET_PDEATHSIG once per exiting thread (the kernel re-parents a child to the next live
    thread and signals it again), so a child can get a burst of SIGTERMs. (Nothing is logged
    from the handler: it may run while the main thread is inside the logging module.)"""
    _Signals.down = False

    def handler(signum, _frame):
        if _Signals.down:
            return
        _Signals.down = True
        raise Shutdown(signal.Signals(signum).name)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def begin_cleanup() -> None:
    """From here on a signal raises nothing: what is being closed is closed whole."""
    _Signals.down = True


def _libc_prctl() -> Callable[..., int] | None:
    try:
        return ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):  # not Linux
        return None


_PRCTL = _libc_prctl()  # looked up here, not in a forked child: the loader's lock may be held by another thread


class _Forker:
    """The pid of the process about to fork, taken just before it forks (os.register_at_fork)."""

    pid = os.getpid()


def _note_forker() -> None:
    _Forker.pid = os.getpid()


os.register_at_fork(before=_note_forker)


def die_with_parent() -> None:
    """preexec_fn of every process a console command starts: SIGTERM to it when its starter dies,
    however (SIGKILL included), so no process outlives the command that started it. A starter that
    died before the request was made (between fork and prctl) is no longer the parent: the child
    leaves at once. The signal comes when the starting *thread* ends, so start children from a
    thread that lives as long as they do (the main thread, or one that waits for them). Without
    prctl (not Linux) the starters' own signal handlers are what stops their children."""
    if _PRCTL is None:
        return
    _PRCTL(PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != _Forker.pid:
        os._exit(128 + signal.SIGTERM)


def request_shutdown() -> None:
    """From any thread: make the main thread raise Shutdown (as SIGTERM does)."""
    os.kill(os.getpid(), signal.SIGTERM)


def setup_logging(verbose: int = 0) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose > 1 else logging.INFO if verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)


def add_subcommand(sub: argparse._SubParsersAction, name: str, help: str, doc: str | None,
                   configure: Callable[[argparse.ArgumentParser], None]) -> None:
    """`lunarfleet NAME`: `configure` adds the flags and sets `func`."""
    configure(sub.add_parser(name, help=help, description=doc, formatter_class=HelpFormatter))


def main_of(prog: str, doc: str | None, configure: Callable[[argparse.ArgumentParser], None],
            argv: list[str] | None = None) -> int:
    """`python -m MODULE` (what the launchers spawn): the same command as `lunarfleet NAME`."""
    p = OneLineParser(prog=prog, description=doc, formatter_class=HelpFormatter)
    configure(p)
    args = p.parse_args(argv)
    return args.func(args)


def run_process(role: str, verbose: int, work: Callable[[ExitStack], int | None],
                on_shutdown: Callable[[Shutdown], int] | None = None,
                errors: tuple[type[Exception], ...] = (SessionError, ValueError)) -> int:
    """Run `work(closing)` as the fleet process `role` and return its exit code.

    `work` registers what it opens on `closing` (`closing.callback(node.close)`), in the order
    it opens them: they are closed last-opened first, whatever happens. `errors` are bad input
    or an unusable session: one `error:` line on stderr, exit 2. A Shutdown (a signal, or the
    run's `exit`) is the normal end of most processes (exit 0); `on_shutdown` says otherwise."""
    setup_logging(verbose)
    timeline.start(role)
    install_shutdown_handlers()
    with ExitStack() as closing:
        try:
            return work(closing) or 0
        except errors as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
        except Shutdown as s:
            if on_shutdown is not None:
                return on_shutdown(s)
            log.info("%s shutting down on %s", role, s)
            return 0
        finally:
            begin_cleanup()  # the ExitStack closes next, and no signal may cut it
