"""Reading files a user may have been sent: data only, bounded, one-line errors.

Every file jaxmobman reads back (scenario archives, gains, sweep chunks and manifests, locks,
tuning checkpoints, study records) goes through these functions:

- only a **regular file** is read: a folder, a FIFO or a device (``/dev/zero``) is refused before
  anything is read, and opening never blocks (``O_NONBLOCK``, which a regular file ignores);
- at most ``limit + 1`` bytes are ever read, whatever the file's size claims, so a file that grows
  or lies about its size costs ``limit`` bytes at most;
- JSON is parsed strictly: a repeated key, ``NaN`` / ``Infinity``, nesting too deep or an integer
  of more digits than Python converts are refused with the file named;
- ``.npz`` archives are read member by member, each ``.npy`` header checked before its data:
  no Python objects (pickles), every dimension a non-negative integer, the total within a limit;
  the data is read with ``np.frombuffer``, never ``np.load``.

Nothing here unpickles or evaluates anything. Errors are the caller's ``error`` class (a
``ValueError`` subclass), with the path first.
"""

from __future__ import annotations

import ast
import io
import json
import math
import os
import stat
import tokenize
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np


class FileError(ValueError):
    """A file that cannot be read as what it should be (the message names it and the problem)."""


def _short(text: object, limit: int = 160) -> str:
    text = str(text)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def open_regular(path: str | Path, what: str = "file", error: type[ValueError] = FileError) -> BinaryIO:
    """``path`` opened for binary reading, refused unless it is a regular file.

    The file is opened without blocking (a FIFO with no writer would otherwise hang ``open``),
    then checked with ``fstat`` on the open descriptor (no race between the check and the read).

    Raises:
      error: ``"<path>: not found; expected <what>"``, ``"<path>: is a directory, expected <what>"``, ...
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
    except FileNotFoundError:
        raise error(f"{path}: not found; expected {what}") from None
    except IsADirectoryError:
        raise error(f"{path}: is a directory, expected {what}") from None
    except OSError as exc:
        raise error(f"{path}: cannot open {what} ({exc.strerror or exc})") from None
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            raise error(f"{path}: is {_kind(mode)}, expected {what} (a regular file)")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_bounded(path: str | Path, limit: int, what: str = "file", error: type[ValueError] = FileError) -> bytes:
    """The bytes of the regular file ``path``, refused past ``limit`` bytes (at most ``limit + 1``
    are read, whatever its size claims)."""
    with open_regular(path, what, error) as f:
        try:
            data = f.read(limit + 1)
        except OSError as exc:
            raise error(f"{path}: cannot read {what} ({exc.strerror or exc})") from None
    if len(data) > limit:
        raise error(f"{path}: more than {limit:,} bytes; {what} is at most {limit:,}")
    return data


def _pairs_once(source: str, error: type[ValueError]) -> Callable[[list], dict]:
    def hook(pairs: list) -> dict:
        out = {}
        for key, value in pairs:
            if key in out:
                raise error(f"{source}: the key {_short(key, 60)!r} appears twice; expected each key once")
            out[key] = value
        return out

    return hook


def _no_constant(source: str, error: type[ValueError]) -> Callable[[str], Any]:
    def hook(name: str) -> Any:
        raise error(f"{source}: {name} is not a JSON number; expected finite numbers")

    return hook


def parse_json(
    text: bytes | str,
    source: str,
    what: str = "JSON",
    error: type[ValueError] = FileError,
    allow_constants: bool = False,
) -> Any:
    """Strict JSON (see the module docstring) from ``text``, errors naming ``source``;
    ``allow_constants`` admits ``NaN`` and ``Infinity`` (a record's diverged values)."""
    constant = float if allow_constants else _no_constant(source, error)
    try:
        if isinstance(text, bytes):
            text = text.decode("utf-8")
        return json.loads(text, object_pairs_hook=_pairs_once(source, error), parse_constant=constant)
    except UnicodeDecodeError:
        raise error(f"{source}: not a text (JSON) file; expected {what}") from None
    except json.JSONDecodeError as exc:
        raise error(f"{source}: not valid JSON ({_short(exc)}); expected {what}") from None
    except RecursionError:
        raise error(f"{source}: JSON nested too deeply; expected {what}") from None
    except error:
        raise
    except ValueError as exc:  # e.g. an integer of more digits than Python converts
        raise error(f"{source}: {_short(exc)}; expected {what}") from None


def read_json(
    path: str | Path,
    limit: int,
    what: str = "a JSON file",
    error: type[ValueError] = FileError,
    allow_constants: bool = False,
) -> Any:
    """The strict JSON content of the regular file ``path`` of at most ``limit`` bytes."""
    return parse_json(read_bounded(path, limit, what, error), str(path), what, error, allow_constants)


# --------------------------------------------------------------------------------------------------
# .npz archives, without np.load
# --------------------------------------------------------------------------------------------------

#: Most members an archive may hold (a scenario file has five, a sweep's metrics about twenty).
MAX_MEMBERS = 256
#: Most bytes an .npy header may take (NumPy writes 128; version 2 allows 4 GiB).
MAX_HEADER_BYTES = 64 * 1024


def _read_header(f: BinaryIO, source: str, name: str, error: type[ValueError]) -> tuple[tuple, bool, np.dtype]:
    """``(shape, fortran_order, dtype)`` of an .npy member, parsed as a literal (never evaluated)
    and checked: a dict of exactly the three keys, a shape of non-negative integers, no objects."""
    magic = f.read(8)
    if len(magic) < 8 or magic[:6] != b"\x93NUMPY":
        raise error(f"{source}: {name} is not an .npy array (no NumPy magic)")
    major = magic[6]
    size_bytes = {1: 2, 2: 4, 3: 4}.get(major)
    if size_bytes is None:
        raise error(f"{source}: {name} has .npy format version {major}.{magic[7]}; expected 1, 2 or 3")
    raw = f.read(size_bytes)
    if len(raw) < size_bytes:
        raise error(f"{source}: {name} is truncated inside its header")
    length = int.from_bytes(raw, "little")
    if length > MAX_HEADER_BYTES:
        raise error(f"{source}: {name} has a header of {length:,} bytes; expected at most {MAX_HEADER_BYTES:,}")
    header = f.read(length)
    if len(header) < length:
        raise error(f"{source}: {name} is truncated inside its header ({len(header)} of {length} bytes)")
    try:
        text = header.decode("utf-8" if major == 3 else "latin1")
        value = ast.literal_eval(text)
    except (SyntaxError, ValueError, TypeError, MemoryError, RecursionError, tokenize.TokenError, UnicodeDecodeError):
        raise error(f"{source}: {name} has a header that is not a Python literal: {_short(header, 80)!r}") from None
    if not (isinstance(value, dict) and set(value) == {"descr", "fortran_order", "shape"}):
        raise error(f"{source}: {name} has header {_short(value, 80)}; expected the keys descr, fortran_order, shape")
    shape, fortran = value["shape"], value["fortran_order"]
    if not (isinstance(shape, tuple) and all(type(d) is int and d >= 0 for d in shape)):
        raise error(f"{source}: {name} has shape {_short(shape, 80)}; expected a tuple of integers >= 0")
    if type(fortran) is not bool:
        raise error(f"{source}: {name} has fortran_order {_short(fortran, 40)!r}; expected True or False")
    try:
        dtype = np.lib.format.descr_to_dtype(value["descr"])
    except (TypeError, ValueError) as exc:
        raise error(f"{source}: {name} has dtype {_short(value['descr'], 60)!r}: {_short(exc, 80)}") from None
    if dtype.hasobject:
        raise error(f"{source}: {name} holds Python objects ({dtype}); pickles are refused")
    if dtype.itemsize == 0 and math.prod(shape) > 0:
        raise error(f"{source}: {name} has dtype {dtype} of no size")
    return shape, fortran, dtype


def read_npz(
    path: str | Path,
    max_bytes: int,
    error: type[ValueError] = FileError,
    what: str = "an .npz archive",
    rows: Callable[[str, tuple], int | None] | None = None,
    limit_note: str = "",
) -> dict[str, np.ndarray]:
    """The arrays of the .npz archive ``path`` (a regular file), each ``.npy`` header checked
    before its data is read (:func:`parse_npz`)."""
    with open_regular(path, what, error) as f:
        return parse_npz(f, str(path), max_bytes, error, what, rows, limit_note)


def parse_npz(
    f: BinaryIO | bytes,
    source: str,
    max_bytes: int,
    error: type[ValueError] = FileError,
    what: str = "an .npz archive",
    rows: Callable[[str, tuple], int | None] | None = None,
    limit_note: str = "",
) -> dict[str, np.ndarray]:
    """The arrays of an .npz archive given as a seekable binary file or as its bytes, each ``.npy``
    header checked before its data is read.

    Args:
      source: what the errors name (the file's path).
      max_bytes: the most bytes of array data read in all (from the headers, before reading).
      rows: ``rows(name, shape)`` -> how many rows of that member to read (None: all); the rest of
        the member is never read.
      limit_note: appended to the size-limit error (e.g. how a flag limits the rows read).

    Raises:
      error: naming ``source`` and the member: not a zip archive, truncated, a bad CRC, a header
        that is not a literal, a negative or non-integer dimension, objects, data beyond
        ``max_bytes``.
    """
    import zipfile
    import zlib

    if isinstance(f, bytes):
        f = io.BytesIO(f)
    head = f.read(6)
    if not head:
        raise error(f"{source}: the file is empty; expected {what}")
    if head == b"\x93NUMPY":
        raise error(f"{source}: a single array (.npy); expected {what}")
    f.seek(0)
    arrays: dict[str, np.ndarray] = {}
    total = 0
    try:
        if not zipfile.is_zipfile(f):
            raise error(f"{source}: not an .npz archive (no zip directory: truncated, or another format)")
        f.seek(0)
        with zipfile.ZipFile(f) as archive:
            members = [info for info in archive.infolist() if info.filename.endswith(".npy")]
            if len(members) > MAX_MEMBERS:
                raise error(f"{source}: {len(members)} arrays; expected at most {MAX_MEMBERS}")
            for info in members:
                name = info.filename[:-4]
                if name in arrays:
                    raise error(f"{source}: the array {_short(name, 60)!r} appears twice")
                with archive.open(info) as member:
                    shape, fortran, dtype = _read_header(member, source, name, error)
                    kept = shape
                    wanted = None if rows is None else rows(name, shape)
                    if wanted is not None and len(shape) >= 1 and not fortran:
                        kept = (min(shape[0], wanted), *shape[1:])
                    nbytes = math.prod(kept) * dtype.itemsize
                    total += nbytes
                    if total > max_bytes:
                        raise error(
                            f"{source}: {name} is {shape} {dtype} by its header: the file's arrays would take "
                            f"{total / 2**30:.3g} GiB, beyond the {max_bytes / 2**30:.3g} GiB limit{limit_note}"
                        )
                    data = member.read(nbytes)
                    if len(data) < nbytes:
                        raise error(f"{source}: {name} is truncated ({len(data)} of {nbytes} bytes)")
                    arrays[name] = np.frombuffer(data, dtype).reshape(kept, order="F" if fortran else "C").copy()
    except error:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, zlib.error, EOFError, OSError, ValueError, KeyError) as exc:
        raise error(f"{source}: not a readable .npz archive ({type(exc).__name__}: {_short(exc)})") from None
    except NotImplementedError as exc:  # a compression method zipfile does not know
        raise error(f"{source}: not a readable .npz archive ({_short(exc)})") from None
    return arrays


def npz_bytes(arrays: dict[str, Any]) -> bytes:
    """An uncompressed .npz archive of ``arrays`` (no object arrays), as bytes."""
    buffer = io.BytesIO()
    np.savez(buffer, allow_pickle=False, **{k: np.asarray(v) for k, v in arrays.items()})
    return buffer.getvalue()


__all__ = [
    "FileError",
    "npz_bytes",
    "open_regular",
    "parse_json",
    "parse_npz",
    "read_bounded",
    "read_json",
    "read_npz",
]
