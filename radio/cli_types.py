"""Argument types that check a value's range where argparse parses it, so that a bad value is
refused in one line (`error: argument --x: ...`, exit 2) before anything starts, and one
parser class that prints argparse's errors as that one line, without the usage block."""
from __future__ import annotations

import argparse
import math
import re
import sys
from collections.abc import Callable
from typing import NoReturn


# what argparse must take as a value, not an option: a negative number, with a unit or not (`--delay -5ms`
# then reaches the duration check and its real message, instead of "expected one argument")
_NEGATIVE_VALUE = re.compile(r"^-(\d+\.?\d*|\.\d+)([a-zA-Z]+)?$")


class OneLineParser(argparse.ArgumentParser):
    """argparse, but an error is one line on stderr (usage is what --help is for), and a negative
    value with a unit is a value."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = _NEGATIVE_VALUE

    def error(self, message: str) -> NoReturn:
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        sys.exit(2)


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written, and every option's default after its help — unless the help already
    says what the default is, or there is none to say (None, False of a switch, an empty list)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        d = action.default
        if "default" in text or d in (None, False, [], argparse.SUPPRESS) or not action.option_strings:
            return text
        shown = " ".join(map(str, d)) if isinstance(d, (list, tuple)) else d
        return f"{text} (default: {str(shown).replace('%', '%%')})".lstrip()


class SubcommandParser(OneLineParser):
    """A subcommand's parser: one-line errors, and HelpFormatter unless it asks for another."""

    def __init__(self, *args, formatter_class: type[argparse.HelpFormatter] = HelpFormatter, **kwargs):
        super().__init__(*args, formatter_class=formatter_class, **kwargs)

    def parse_known_args(self, args=None, namespace=None):
        """A subcommand reads the rest of the command line, so what it does not know is refused in its
        own name (`lunarfleet launch: error: unrecognized arguments: ...`): argparse would leave the
        leftovers to the top parser, whose error names `lunarfleet` alone, one prefix among several."""
        namespace, extras = super().parse_known_args(args, namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace, extras


def _number(parse: Callable[[str], float], lo: float | None, hi: float | None, lo_open: bool,
            what: str) -> Callable[[str], float]:
    def check(text: str):
        try:
            x = parse(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if isinstance(x, float) and not math.isfinite(x):
            raise argparse.ArgumentTypeError(f"{text!r} is not finite")
        if lo is not None and (x < lo or (lo_open and x == lo)):
            raise argparse.ArgumentTypeError(f"{text} is invalid: must be {'>' if lo_open else '>='} {lo:g}")
        if hi is not None and x > hi:
            raise argparse.ArgumentTypeError(f"{text} is invalid: must be <= {hi:g}")
        return x
    check.__name__ = what  # argparse names the type in its messages
    return check


positive_int = _number(int, 1, None, False, "an integer")
non_negative_int = _number(int, 0, None, False, "an integer")
port = _number(int, 1, 65535, False, "a port number")
positive_float = _number(float, 0, None, True, "a number")
non_negative_float = _number(float, 0, None, False, "a number")
probability = _number(float, 0, 1, False, "a probability")


# durations: the syntax of the impairment flags (20ms, 1.5s, 300us) on every flag that takes a time;
# a bare number is in the flag's own unit, the one its name ends with (--rto-ms 200 = --rto-ms 0.2s)
_MICROSECONDS = {"us": 1, "ms": 1_000, "s": 1_000_000, "min": 60_000_000}
_DURATION = re.compile(r"\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*(us|ms|s|min)?\s*",
                       re.IGNORECASE | re.ASCII)


def in_unit(text: str, unit: str, bare: str | None = None) -> float:
    """A duration ('20ms', '1.5s', '300us', '1min'; a bare number is in `bare`, default `unit`) in
    `unit`; ValueError if it is none. The one duration syntax of every flag and impairment spec."""
    m = _DURATION.fullmatch(text)
    if m is None:
        raise ValueError(f"{text!r} is not a duration: use e.g. 20ms, 1.5s or 300us")
    return float(m[1]) * (_MICROSECONDS[(m[2] or bare or unit).lower()] / _MICROSECONDS[unit])


def _in_unit(unit: str) -> Callable[[str], float]:
    return lambda text: in_unit(text, unit)


def _duration(unit: str, lo_open: bool) -> Callable[[str], float]:
    return _number(_in_unit(unit), 0, None, lo_open, f"a duration (e.g. 20ms, 1.5s; a bare number is in {unit})")


positive_s, non_negative_s = _duration("s", True), _duration("s", False)
positive_ms, non_negative_ms = _duration("ms", True), _duration("ms", False)
non_negative_us = _duration("us", False)


def parse_address(text: str) -> tuple[str, int]:
    """[HOST:]PORT (HOST default 127.0.0.1; PORT 0 picks a free one); ValueError says what is wrong."""
    host, _, number = text.rpartition(":")
    if not number.isdigit() or not 0 <= int(number) <= 65535 or host.startswith("[") != host.endswith("]"):
        raise ValueError(f"{text!r} is not an address to serve on: use [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765")
    return host.strip("[]") or "127.0.0.1", int(number)
