"""A tuning folder is data: resuming one that was sent to you runs none of its author's code.

The checkpoint is an .npz of arrays and a JSON document (jaxmobman.tune.checkpoint); a pickled
one, what earlier versions wrote, is refused unopened; a crafted or damaged .npz is refused in
one line naming the file, before any scenario is drawn."""

import io
import json
import pickle
import zipfile

import numpy as np
import pytest

from jaxmobman.apps.cli import main
from jaxmobman.runtime.safe_files import npz_bytes, read_npz
from jaxmobman.tune import checkpoint as tuning_checkpoint
from jaxmobman.tune import runner as tune_runner

FLAGS = ["--iterations", "2", "--n-train", "4", "--n-val", "4", "--n-test", "4", "--batch-size", "2"]
FLAGS += ["--horizon", "50", "--validate-every", "1", "--no-progress", "--method", "random", "--popsize", "2"]


class _RunsAShellCommand:
    """What a hostile checkpoint holds: unpickling it runs ``touch MARKER``."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return os.system, (f"touch {self.marker}",)


def _resume(tmp_path, capsys, monkeypatch, early=True):
    """``jaxmobman tune --resume`` on ``tmp_path/run``: (exit code, stderr); with ``early``, fails
    if it drew scenarios (the file checks come first; a leaf's shape is checked against the
    method's own template, built when its loop starts)."""
    if early:
        monkeypatch.setattr(
            tune_runner, "scenario_sets", lambda *a, **k: pytest.fail("scenarios were drawn before the check")
        )
    with pytest.raises(SystemExit) as info:
        main(["tune", "--out", str(tmp_path / "run"), "--resume", *FLAGS])
    return info.value.code, capsys.readouterr().err


def test_a_crafted_pickle_runs_no_code_and_is_refused_in_one_line(tmp_path, capsys, monkeypatch):
    marker = tmp_path / "pwned"
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "checkpoint.pkl").write_bytes(pickle.dumps({"loop": _RunsAShellCommand(marker)}))
    code, err = _resume(tmp_path, capsys, monkeypatch)
    assert code == 2 and not marker.exists()
    last = err.strip().splitlines()[-1]
    assert "checkpoint.pkl: a pickled checkpoint (earlier jaxmobman); pickles can run code" in last
    assert "Traceback" not in err


def _checkpoint_arrays(tmp_path) -> dict:
    """The arrays of a real checkpoint of FLAGS' run (written by a short run)."""
    out = tmp_path / "run"
    assert main(["tune", "--out", str(out), *FLAGS]) == 0
    return read_npz(out / "checkpoint.npz", 1 << 28)


def _document(arrays) -> dict:
    return json.loads(arrays["checkpoint.json"].tobytes())


def _with_document(arrays, document) -> dict:
    return {**arrays, "checkpoint.json": np.frombuffer(json.dumps(document).encode(), np.uint8)}


def _object_member(path):
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "|O", "fortran_order": False, "shape": (1,)})
    with zipfile.ZipFile(path, "a") as z:
        z.writestr("loop.best_x.npy", header.getvalue() + pickle.dumps(_RunsAShellCommand(path.parent / "pwned")))


def _running(document) -> dict:
    """The document of the same run stopped at its first iteration."""
    return {**document, "history": {**document["history"], "status": "running"}, "loop": {**document["loop"], "it": 1}}


CRAFTED = {
    "an object array": (None, "pickles are refused"),
    "garbage": (lambda a: b"\x00garbage" * 100, "not an .npz archive"),
    "no document": (lambda a: npz_bytes({k: v for k, v in a.items() if k != "checkpoint.json"}), "no checkpoint.json"),
    "another format": (lambda a: npz_bytes(_with_document(a, {**_document(a), "format": 99})), "checkpoint format 99"),
    "a leaf of another shape": (  # in a run still going, whose method puts its state back
        lambda a: npz_bytes({**_with_document(a, _running(_document(a))), "loop.best_x": np.zeros(99)}),
        "loop.best_x is (99,) float64; expected",
    ),
    "a random state that is not PCG64": (
        lambda a: npz_bytes(_with_document(a, {**_document(a), "rng": {"bit_generator": "MT19937"}})),
        "not a PCG64 state",
    ),
    "counters that are not numbers": (
        lambda a: npz_bytes(_with_document(a, {**_document(a), "state": {"rollouts": "many"}})),
        "not a complete tuning checkpoint (bad state)",
    ),
    "an iteration beyond the run": (
        lambda a: npz_bytes(_with_document(a, {**_document(a), "loop": {**_document(a)["loop"], "it": 10**9}})),
        "not a complete tuning checkpoint (bad loop.it)",
    ),
}


@pytest.fixture(scope="module")
def real_checkpoint(tmp_path_factory):
    return _checkpoint_arrays(tmp_path_factory.mktemp("tuned"))


@pytest.mark.parametrize("case", list(CRAFTED))
def test_a_crafted_or_damaged_checkpoint_is_refused_by_name(tmp_path, capsys, monkeypatch, real_checkpoint, case):
    make, expected = CRAFTED[case]
    path = tmp_path / "run" / "checkpoint.npz"
    path.parent.mkdir()
    if make is None:
        path.write_bytes(npz_bytes({k: v for k, v in real_checkpoint.items() if k != "loop.best_x"}))
        _object_member(path)
    else:
        path.write_bytes(make(real_checkpoint))
    code, err = _resume(tmp_path, capsys, monkeypatch, early=case != "a leaf of another shape")
    assert code == 2, err
    last = err.strip().splitlines()[-1]
    assert str(path) in last and expected in last, last
    assert not (tmp_path / "run" / "pwned").exists()


def test_the_checkpoint_holds_only_data_and_resumes(tmp_path, capsys):
    arrays = _checkpoint_arrays(tmp_path)
    assert all(a.dtype != object for a in arrays.values())
    document = _document(arrays)
    assert document["format"] == 1 and document["loop"]["it"] == 2 and document["history"]["status"] == "done"
    _, loop = tuning_checkpoint.load(tmp_path / "run" / "checkpoint.npz")
    assert isinstance(loop["best_x"], tuning_checkpoint.SavedTree)
    # Resuming a finished run gives its history back.
    assert main(["tune", "--out", str(tmp_path / "run"), "--resume", *FLAGS]) == 0
    assert "resuming random tuning at iteration 2 of 2" in capsys.readouterr().out


def test_a_plain_rerun_keeps_the_earlier_tuning_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["tune", "--out", str(out), *FLAGS]) == 0
    before = (out / "history.json").read_text()
    assert main(["tune", "--out", str(out), *FLAGS, "--seed", "1"]) == 0
    printed = capsys.readouterr().out
    (kept,) = (out / "earlier").iterdir()
    assert "kept the earlier run's checkpoint.npz, gains.json, history.json" in printed
    assert (kept / "history.json").read_text() == before
    assert json.loads((out / "history.json").read_text())["config"]["seed"] == 1
