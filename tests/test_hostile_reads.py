"""Hostile files, second round: headers that lie about their size, files that never end, JSON
that overflows or repeats itself. Each is refused in one line naming the file, before its data
is read, and nothing is written."""

import io
import json
import os
import subprocess
import sys
import threading
import zipfile

import numpy as np
import pytest
from test_hostile_files import _refused, _valid, _write

import jaxmobman as jm
from jaxmobman.apps.cli import main
from jaxmobman.runtime.safe_files import FileError, read_bounded, read_json, read_npz


def _with_member(tmp_path, name: str, header: bytes, data: bytes = b"\0" * 64):
    """A valid scenario archive whose member ``name`` is replaced by raw ``header + data``."""
    path = tmp_path / "bad.npz"
    _write(path, {k: v for k, v in _valid().items() if k != name})
    with zipfile.ZipFile(path, "a") as z:
        z.writestr(name + ".npy", header + data)
    return path


def _npy_header(shape, descr="<f4") -> bytes:
    """An .npy version 1.0 header with any ``shape`` literal, as a hostile file would hold."""
    text = "{'descr': '" + descr + "', 'fortran_order': False, 'shape': " + shape + ", }"
    text = text.ljust(118) + "\n"
    return b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text.encode()


HEADERS = {
    "negative dimension": ("(-1, 1000, 2)", "expected a tuple of integers >= 0"),
    "negative first dimension within --n": ("(-4, 50, 2)", "expected a tuple of integers >= 0"),
    "float dimension": ("(4.0, 50, 2)", "expected a tuple of integers >= 0"),
    "boolean dimension": ("(True, 50, 2)", "expected a tuple of integers >= 0"),
    "shape not a tuple": ("[4, 50, 2]", "expected a tuple of integers >= 0"),
}


@pytest.mark.parametrize("case", list(HEADERS))
def test_a_header_with_a_negative_or_non_integer_dimension_is_refused(tmp_path, capsys, case):
    shape, expected = HEADERS[case]
    path = _with_member(tmp_path, "joystick", _npy_header(shape))
    err = _refused(tmp_path, capsys, ["sweep", "--n", "4", "--scenarios", str(path)], expected)
    assert f"{path}: joystick has shape" in err


def test_a_header_cut_inside_its_dict_is_refused_through_sweep_and_teleop(tmp_path, capsys):
    text = b"{'descr': '<f4', 'fortran_order': False, 'shape': (4, 5"
    cut = b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text
    path = _with_member(tmp_path, "joystick", cut, b"")
    _refused(tmp_path, capsys, ["sweep", "--scenarios", str(path)], "has a header that is not a Python literal")
    with pytest.raises(SystemExit) as info:
        main(["teleop", "--scenario", str(path), "--record-dir", str(tmp_path / "rec")])
    assert info.value.code == 2
    assert "--scenario: " in capsys.readouterr().err
    assert not (tmp_path / "rec").exists()


def test_a_9_mb_archive_declaring_a_negative_dimension_is_refused_before_it_is_read(tmp_path):
    """The issue's case: ``sweep --n 4`` on 9 MB whose header says (-1, 1000, 2) read 2 GiB and
    reached 4.8 GB resident. Refused from the header, the command's peak stays that of a refusal."""
    path = negative_dimension_archive(tmp_path / "bad.npz")
    assert 8e6 < path.stat().st_size < 10e6
    # VmHWM, the peak of this process's own memory (getrusage's ru_maxrss can carry the forking
    # parent's peak over the exec).
    code = (
        "from jaxmobman.cli import main\n"
        "try:\n"
        f"    main(['sweep', '--n', '4', '--scenarios', {str(path)!r}, '--out', {str(tmp_path / 'out')!r}])\n"
        "except SystemExit as e:\n"
        "    print('exit', e.code)\n"
        "print('peak_kb', [line.split()[1] for line in open('/proc/self/status') if line.startswith('VmHWM')][0])\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert "exit 2" in run.stdout, run.stdout + run.stderr
    assert "expected a tuple of integers >= 0" in run.stderr
    peak_mb = int(run.stdout.split("peak_kb")[1]) / 1024
    assert peak_mb < 400, f"peak resident size {peak_mb:.0f} MB"
    assert not (tmp_path / "out").exists()


def negative_dimension_archive(path):
    """The issue's 9 MB archive: a joystick whose header declares (-1, 1000, 2) float32, over
    2,097,152,000 bytes of zeros deflated at level 1 (which reshape(-1) would have accepted)."""
    np.savez(path, dt=np.asarray(0.01), obstacles=np.ones((4, 3, 2), np.float32))
    with zipfile.ZipFile(path, "a", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as z:
        with z.open("joystick.npy", "w", force_zip64=True) as f:
            f.write(_npy_header("(-1, 1000, 2)"))
            block = bytes(16 << 20)
            for _ in range(2_097_152_000 // len(block)):
                f.write(block)
            f.write(bytes(2_097_152_000 % len(block)))
    return path


def _fifo(tmp_path):
    path = tmp_path / "fifo"
    os.mkfifo(path)
    return path


@pytest.mark.parametrize("flag", ["--scenarios", "--gains"])
@pytest.mark.parametrize("kind", ["the zero device", "a FIFO"])
def test_devices_and_fifos_are_refused_without_reading(tmp_path, capsys, flag, kind):
    path = "/dev/zero" if kind == "the zero device" else str(_fifo(tmp_path))
    done = []
    worker = threading.Thread(target=lambda: done.append(_refused_quietly(tmp_path, flag, path)), daemon=True)
    worker.start()
    worker.join(30)
    assert done, f"{flag} {kind}: still reading after 30 s"
    code, err = done[0]
    assert code == 2
    expected = "a character device" if kind == "the zero device" else "a FIFO (named pipe)"
    assert f"{path}: is {expected}" in err, err


def _refused_quietly(tmp_path, flag, path):
    import contextlib

    err = io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as info:
        main(["sweep", "--n", "2", flag, path, "--out", str(tmp_path / "out"), "--no-progress"])
    return info.value.code, err.getvalue()


def test_reads_stop_at_the_limit_whatever_the_size_claims(tmp_path):
    path = tmp_path / "big.json"
    path.write_bytes(b" " * 5000)
    with pytest.raises(FileError, match="more than 4,096 bytes"):
        read_bounded(path, 4096, "a test file")
    assert len(read_bounded("/proc/self/status", 1 << 20, "a proc file")) > 0  # size 0 on disk, read to its end
    with pytest.raises(FileError, match="is a character device"):
        read_json("/dev/zero", 1 << 20)
    with pytest.raises(FileError, match="is a directory"):
        read_npz(tmp_path, 1 << 20)


def _gains_text(**raw) -> str:
    """A gains file's text with some values given as raw JSON text."""
    data = jm.Gains().to_dict()
    body = ", ".join(f'"{k}": {raw.pop(k) if k in raw else json.dumps(v)}' for k, v in data.items())
    return "{" + body + "".join(f', "{k}": {v}' for k, v in raw.items()) + "}"


GAINS = {
    "4000-digit integer": (_gains_text(alpha_max="9" * 4000), "alpha_max: an integer of 4000 digits"),
    "5000-digit integer": (_gains_text(alpha_max="9" * 5000), "Exceeds the limit (4300 digits)"),
    "duplicate key": (_gains_text(transition_time="0.5") + "", None),
    "null value": (_gains_text(alpha_max="null"), "got null None"),
    "NaN value": (_gains_text(alpha_max="NaN"), "Gains.alpha_max: expected finite values, got nan"),
}


@pytest.mark.parametrize("case", list(GAINS))
def test_gains_files_that_overflow_repeat_or_hold_null_are_refused_by_name(tmp_path, capsys, case):
    text, expected = GAINS[case]
    if case == "duplicate key":
        text = text[:-1] + ', "alpha_max": 3.0}'
        expected = "the key 'alpha_max' appears twice"
    path = tmp_path / "gains.json"
    path.write_text(text)
    err = _refused(tmp_path, capsys, ["sweep", "--n", "2", "--gains", str(path)], expected)
    assert f"--gains: {path}: " in err
    assert "Traceback" not in err


def test_a_header_beyond_the_longest_horizon_is_refused_before_its_rows_are_read(tmp_path, capsys):
    from jaxmobman.runtime import argtypes
    from jaxmobman.sim import scenario

    assert argtypes.MAX_HORIZON == scenario.MAX_HORIZON
    path = _with_member(tmp_path, "joystick", _npy_header(f"(4, {scenario.MAX_HORIZON + 1}, 2)"))
    _refused(
        tmp_path, capsys, ["sweep", "--n", "1", "--scenarios", str(path)], "a horizon of 1000001; expected at most"
    )
