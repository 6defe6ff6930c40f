"""Command-line flag types: bounded numbers, lists, writable folders, output files."""

from __future__ import annotations

import argparse
import math
import tempfile
from pathlib import Path


def checked(name: str, convert, ok, expected: str):
    """An argparse type: ``convert(text)`` that ``ok`` accepts, the error naming the flag ``name``
    and what was ``expected``."""

    def parse(text: str):
        shown = text if len(text) <= 60 else f"{text[:30]}...({len(text)} characters)"
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name} = {shown!r}: expected {expected}") from None
        if not ok(value):
            shown = str(value) if len(text) <= 60 else shown
            raise argparse.ArgumentTypeError(f"{name} = {shown}: expected {expected}")
        return value

    return parse


def positive_int(name: str, most: int = 2**31 - 1):
    """An integer in [1, ``most``] (default: what an int32 index holds, as the scenario stream's)."""
    return checked(name, int, lambda v: 1 <= v <= most, f"an integer in [1, {most}]")


#: Seeds the command line takes: NumPy's legacy generator (which CMA-ES seeds with seed + 1) takes
#: at most 2**32 - 1.
MAX_SEED = 2**32 - 2


def seed(name: str = "--seed"):
    return checked(name, int, lambda v: 0 <= v <= MAX_SEED, f"an integer in [0, {MAX_SEED}]")


def int_in(name: str, least: int, most: int):
    return checked(name, int, lambda v: least <= v <= most, f"an integer in [{least}, {most}]")


def non_negative_float(name: str):
    return checked(name, float, lambda v: math.isfinite(v) and v >= 0, "a finite number >= 0")


def int_list(flag: str):
    """An argparse type: comma-separated integers, at least one (their range is checked where they
    are used, e.g. ``tuning_study.check_distinct``)."""

    def parse(text: str) -> tuple[int, ...]:
        try:
            values = tuple(int(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} = {text!r}: expected comma-separated integers") from None
        if not values:
            raise argparse.ArgumentTypeError(f"{flag} = {text!r}: expected at least one integer")
        return values

    return parse


def part(text: str) -> tuple[int, int]:
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--part {text!r}: expected I/P, e.g. 0/4") from None
    if not (count >= 1 and 0 <= index < count):
        raise argparse.ArgumentTypeError(f"--part {text!r}: expected 0 <= I < P")
    return index, count


def check_writable(parser: argparse.ArgumentParser, out: str, flag: str = "--out") -> Path:
    """The output folder ``out``, created and checked writable; the root folder, an empty name
    and a file are refused (results would be strewn over a folder that is not the run's)."""
    if not out.strip():
        parser.error(f"{flag} {out!r}: expected a folder name")
    path = Path(out)
    if path.resolve() == Path(path.resolve().anchor):
        parser.error(f"{flag} {out}: the root folder; expected a folder of its own for the results")
    if path.exists() and not path.is_dir():
        parser.error(f"{flag} {out}: is a file; expected a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-test-"):
            pass
    except OSError as exc:
        parser.error(f"{flag} {out}: cannot write there ({exc.strerror or exc})")
    return path


def check_output_file(parser: argparse.ArgumentParser, flag: str, name: str, example: str) -> Path:
    """An output file that the command writes at its end, checked before the work: a name, not a
    folder or a device, in a folder that can be written."""
    path = Path(name)
    if not name.strip() or name.endswith(("/", "\\")):
        parser.error(f"{flag} {name!r}: expected a file name")
    if path.is_dir():
        parser.error(f"{flag} {name}: is a folder; expected a file name (e.g. {Path(name) / example})")
    if path.exists() and not path.is_file():
        parser.error(f"{flag} {name}: is not a regular file (a device or a pipe); expected a file name")
    check_writable(parser, str(path.parent), flag)
    return path


#: The longest horizon the command line takes (``scenario.MAX_HORIZON``: 10**6 steps, said here
#: again only so that building the parser imports no JAX; a test checks the two agree).
MAX_HORIZON = 10**6
#: The most bytes of joystick set-points one chunk of random scenarios may take; a long horizon
#: gets a smaller default chunk.
MAX_CHUNK_SETPOINT_BYTES = 1 << 30


def port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--port = {text!r}: expected an integer in [0, 65535]") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"--port = {value}: expected an integer in [0, 65535]")
    return value
