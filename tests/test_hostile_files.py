"""Hostile scenario and gains files: each is refused with the file and the problem named, nothing
written and no traceback; the harmless odd cases (no obstacle slot) are handled."""

import io
import json
import zipfile

import numpy as np
import pytest

import jaxmobman as jm
from jaxmobman.apps.cli import main
from jaxmobman.sim import scenario as scenario_module


def _valid(n=4, t=50, k=3):
    rng = np.random.default_rng(0)
    return {
        "joystick": rng.normal(scale=0.2, size=(n, t, 2)).astype(np.float32),
        "dt": np.asarray(0.01),
        "obstacles": rng.uniform(1.5, 3.0, size=(n, k, 2)).astype(np.float32),
        "obstacle_mask": np.ones((n, k), bool),
        "q0": np.tile(np.array([0.6, -1.2, 0, 0, 0, 0, 0], np.float32), (n, 1)),
    }


def _write(path, arrays, compressed=False):
    (np.savez_compressed if compressed else np.savez)(path, **arrays)
    return path


def _refused(tmp_path, capsys, args, expected):
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        main([*args, "--out", str(out), "--no-progress"])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert expected in err, err
    assert len(err.splitlines()[-1]) < 400, "error lines are cut to a readable length"
    assert not out.exists(), "nothing is written"
    return err


def _truncated(tmp_path):
    good = _write(tmp_path / "good.npz", _valid()).read_bytes()
    (tmp_path / "bad.npz").write_bytes(good[: len(good) // 2])


def _bad_crc(tmp_path):
    raw = bytearray(_write(tmp_path / "good.npz", _valid()).read_bytes())
    with zipfile.ZipFile(io.BytesIO(bytes(raw))) as z:
        info = z.getinfo("joystick.npy")
    raw[info.header_offset + 30 + len(info.filename) + 200] ^= 0xFF  # a byte of the joystick's data
    (tmp_path / "bad.npz").write_bytes(bytes(raw))


def _empty(tmp_path):
    (tmp_path / "bad.npz").write_bytes(b"")


def _npy(tmp_path):
    np.save(tmp_path / "bad.npy", _valid()["joystick"])
    (tmp_path / "bad.npy").rename(tmp_path / "bad.npz")


def _replace(**changes):
    def make(tmp_path):
        _write(tmp_path / "bad.npz", {**_valid(), **changes})

    return make


def _huge_header(tmp_path):
    """A member whose header claims 745 GiB, with 16 bytes of data."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": (100_000_000_000 // 2, 2)}
    )
    arrays = {k: v for k, v in _valid().items() if k != "joystick"}
    _write(tmp_path / "bad.npz", arrays)
    with zipfile.ZipFile(tmp_path / "bad.npz", "a") as z:
        z.writestr("joystick.npy", header.getvalue() + b"\0" * 16)


FILES = {
    "truncated archive": (_truncated, "not an .npz archive"),
    "bad CRC": (_bad_crc, "Bad CRC-32"),
    "empty file": (_empty, "the file is empty"),
    ".npy as --scenarios": (_npy, "a single array (.npy)"),
    "complex dt": (_replace(dt=np.asarray(0.01 + 1j)), "dt has dtype complex128"),
    "string dt": (_replace(dt=np.asarray("0.01")), "dt has dtype <U4"),
    "dt 1e30": (_replace(dt=np.asarray(1e30)), "dt = 1e+30: expected a control period"),
    "dt 1e-300": (_replace(dt=np.asarray(1e-300)), "dt = 1e-300: expected a control period"),
    "obstacles at 1e30": (_replace(obstacles=np.full((4, 3, 2), 1e30)), "obstacles[0, 0, 0] = 1e+30"),
    "joystick NaN": (_replace(joystick=np.full((4, 50, 2), np.nan, np.float32)), "joystick[0, 0, 0] = nan"),
    "integer joystick": (_replace(joystick=np.zeros((4, 50, 2), np.int64)), "joystick has dtype int64"),
    "object array": (_replace(q0=np.array([object()] * 7, dtype=object)), None),
    "header of 745 GiB": (_huge_header, "beyond the 4 GiB limit"),
}


@pytest.mark.parametrize("case", list(FILES))
def test_bad_scenario_files_are_refused_by_name(tmp_path, capsys, case):
    make, expected = FILES[case]
    make(tmp_path)
    if case == "object array":  # numpy itself refuses to save it without pickles: the archive is made by hand
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "|O", "fortran_order": False, "shape": (4, 7)})
        _write(tmp_path / "bad.npz", {k: v for k, v in _valid().items() if k != "q0"})
        with zipfile.ZipFile(tmp_path / "bad.npz", "a") as z:
            z.writestr("q0.npy", header.getvalue() + b"\0" * 224)
        expected = "pickles are refused"
    err = _refused(tmp_path, capsys, ["sweep", "--scenarios", str(tmp_path / "bad.npz")], expected)
    assert str(tmp_path / "bad.npz") in err


def test_n_limits_what_is_read_from_a_large_scenario_file(tmp_path, capsys, monkeypatch):
    """A compressed file whose joystick is larger than the limit is refused from its header, and
    with --n only that many scenarios are read (the limit then holds)."""
    big = _valid(n=64, t=2000)
    big["joystick"] = np.zeros_like(big["joystick"])
    _write(tmp_path / "big.npz", big, compressed=True)
    monkeypatch.setattr(scenario_module, "MAX_FILE_BYTES", 512 * 1024)  # the file's arrays: 1 MB
    _refused(tmp_path, capsys, ["sweep", "--scenarios", str(tmp_path / "big.npz")], "beyond the 0.000488 GiB limit")
    sc = jm.load_scenarios(tmp_path / "big.npz", max_n=2)
    assert sc.batch_size == 2 and sc.horizon == 2000


def test_no_obstacle_slot_is_handled_in_files_and_in_the_generator(tmp_path):
    arrays = _valid()
    arrays["obstacles"] = np.zeros((4, 0, 2), np.float32)
    arrays["obstacle_mask"] = np.zeros((4, 0), bool)
    _write(tmp_path / "none.npz", arrays)
    sc = jm.load_scenarios(tmp_path / "none.npz")
    assert sc.obstacles.shape == (4, 1, 2) and not bool(np.any(np.asarray(sc.obstacle_mask)))
    assert (
        main(["sweep", "--scenarios", str(tmp_path / "none.npz"), "--out", str(tmp_path / "a"), "--no-progress"]) == 0
    )
    assert (
        main(["sweep", *"--n 4 --horizon 50 --obstacles 0".split(), "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    )
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["collision_rate"] == 0.0 and not (tmp_path / "b" / "chunks").exists()


def _gains_with(**changes):
    return {**jm.Gains().to_dict(), **changes}


GAINS = {
    "1e308": (lambda p: p.write_text(json.dumps(_gains_with(K=[1e308] * 4))), "expected values within +-1e+06"),
    "1e-308": (lambda p: p.write_text(json.dumps(_gains_with(transition_time=1e-308))), "transition_time: 1e-308"),
    "string number": (lambda p: p.write_text(json.dumps(_gains_with(alpha_max="2.5"))), "got str '2.5'"),
    "boolean": (lambda p: p.write_text(json.dumps(_gains_with(alpha_max=True))), "got bool True"),
    "deep JSON": (lambda p: p.write_text("[" * 200_000 + "]" * 200_000), "nested too deeply"),
    "directory": (lambda p: p.mkdir(), "is a directory"),
    "50 MB": (lambda p: p.write_text(json.dumps({"x" * 50_000_000: 1})), "more than 1,048,576 bytes"),
    "not JSON": (lambda p: p.write_bytes(b"\xff\xfe\x00garbage"), "not a text (JSON) file"),
}


@pytest.mark.parametrize("case", list(GAINS))
def test_bad_gains_files_are_refused_by_name(tmp_path, capsys, case):
    make, expected = GAINS[case]
    path = tmp_path / "gains.json"
    make(path)
    err = _refused(tmp_path, capsys, ["sweep", "--n", "2", "--gains", str(path)], expected)
    assert str(path) in err
