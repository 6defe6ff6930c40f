"""Hostile use of a sweep folder, second round: chunks that are truncated, garbage or edited,
locks and manifests left half written, results in the way, flags that overflow. Each is
recovered from with a warning, or refused in one line before any work; nothing earlier is lost."""

import json
import os
import time

import numpy as np
import pytest

from jaxmobman.apps.cli import main
from jaxmobman.eval.sweep import LOCK_NAME, load_sweep
from jaxmobman.runtime import folder_lock
from jaxmobman.runtime.safe_files import npz_bytes, read_npz

TINY = ["--n", "8", "--horizon", "60", "--chunk-size", "2", "--no-progress"]


def _sweep(out, *extra):
    return main(["sweep", *TINY, "--out", str(out), *extra])


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted sweep (its metrics) and, beside it, the chunks of the same sweep."""
    folder = tmp_path_factory.mktemp("reference")
    assert _sweep(folder / "whole") == 0
    _, metrics = load_sweep(folder / "whole")
    return metrics


def _interrupted(tmp_path, monkeypatch):
    """A sweep stopped after its second chunk: its folder, holding two chunks."""
    from jaxmobman.eval import sweep

    real, calls = sweep.write_chunk, {"n": 0}

    def stop_after_two(*args):
        calls["n"] += 1
        path = real(*args)
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return path

    monkeypatch.setattr(sweep, "write_chunk", stop_after_two)
    out = tmp_path / "cut"
    with pytest.raises(KeyboardInterrupt):
        _sweep(out)
    monkeypatch.setattr(sweep, "write_chunk", real)
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 2
    return out, chunks


def _edited(path):
    """The chunk with one scenario's success flipped, still a valid archive."""
    arrays = read_npz(path, 1 << 30)
    arrays["success"] = ~arrays["success"].astype(bool) if arrays["success"].dtype == bool else 1 - arrays["success"]
    path.write_bytes(npz_bytes(arrays))


CORRUPTIONS = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 2]),
    "garbage": lambda p: p.write_bytes(os.urandom(p.stat().st_size)),
    "edited, still a valid zip": _edited,
    "empty": lambda p: p.write_bytes(b""),
}


@pytest.mark.parametrize("case", list(CORRUPTIONS))
def test_a_bad_chunk_is_computed_again_with_a_warning(tmp_path, monkeypatch, capsys, reference, case):
    out, chunks = _interrupted(tmp_path, monkeypatch)
    CORRUPTIONS[case](chunks[0])
    capsys.readouterr()
    assert _sweep(out, "--resume") == 0
    printed = capsys.readouterr().out
    assert f"warning: {chunks[0]}" in printed and "computing this chunk again" in printed, printed
    assert "1 of 4 chunks already done" in printed
    _, metrics = load_sweep(out)
    for name, values in reference.items():
        np.testing.assert_array_equal(metrics[name], values, err_msg=name)


def test_a_junk_manifest_is_named_and_the_chunks_judged_by_their_own_run_id(tmp_path, monkeypatch, capsys, reference):
    out, _ = _interrupted(tmp_path, monkeypatch)
    (out / "chunks" / "manifest.json").write_text("not json at all")
    capsys.readouterr()
    assert _sweep(out, "--resume") == 0
    printed = capsys.readouterr().out
    assert f"warning: {out / 'chunks' / 'manifest.json'}: not valid JSON" in printed
    assert "2 of 4 chunks already done" in printed
    np.testing.assert_array_equal(load_sweep(out)[1]["success"], reference["success"])


@pytest.mark.parametrize("content", [b"", b"\0\0garbage", b"[1, 2, 3]", b'"a string"'])
def test_an_empty_or_garbage_lock_is_named_with_its_age_and_taken_over_when_old(tmp_path, capsys, content):
    out = tmp_path / "d"
    out.mkdir()
    lock = out / LOCK_NAME
    lock.write_bytes(content)
    with pytest.raises(SystemExit):
        _sweep(out)
    err = capsys.readouterr().err
    assert f"{lock}: a lock file that is empty or unreadable, written" in err and f"remove {lock}" in err, err
    old = time.time() - 2 * folder_lock.UNWRITTEN_LOCK_S
    os.utime(lock, (old, old))  # as a writer killed between creating and writing it leaves it
    assert _sweep(out) == 0
    assert "taking over a lock file that is empty or unreadable" in capsys.readouterr().out
    assert not lock.exists()


def test_a_plain_rerun_keeps_the_earlier_results_of_another_configuration(tmp_path, capsys):
    out = tmp_path / "d"
    assert _sweep(out, "--seed", "1") == 0
    first = (out / "metrics.npz").read_bytes()
    run = json.loads((out / "summary.json").read_text())["run_id"]
    assert _sweep(out, "--seed", "2") == 0
    assert f"kept the earlier run's summary.json, metrics.npz in {out / 'earlier' / f'run-{run}'}" in (
        capsys.readouterr().out
    )
    assert (out / "earlier" / f"run-{run}" / "metrics.npz").read_bytes() == first
    assert json.loads((out / "summary.json").read_text())["seed"] == 2
    # The same configuration again: the same results, said so.
    assert _sweep(out, "--seed", "2") == 0
    assert "replacing the earlier results of this same sweep" in capsys.readouterr().out


def test_resume_with_another_configuration_keeps_the_finished_results(tmp_path, capsys):
    out = tmp_path / "d"
    assert _sweep(out, "--seed", "1") == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    with pytest.raises(SystemExit):
        _sweep(out, "--seed", "2", "--resume")
    assert "holds the finished results of a sweep with another configuration" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_a_plain_rerun_keeps_the_chunks_of_an_interrupted_run_of_another_configuration(tmp_path, monkeypatch):
    out, chunks = _interrupted(tmp_path, monkeypatch)
    run = json.loads((out / "chunks" / "manifest.json").read_text())["run_id"]
    assert _sweep(out, "--seed", "5") == 0
    kept = out / "earlier" / f"run-{run}" / "chunks"
    assert sorted(p.name for p in kept.glob("chunk_*.npz")) == [c.name for c in chunks]


@pytest.mark.parametrize("name", ["metrics.npz", "summary.json"])
def test_a_result_path_in_the_way_is_refused_before_the_work(tmp_path, capsys, monkeypatch, name):
    from jaxmobman.eval import sweep

    out = tmp_path / "d"
    (out / name).mkdir(parents=True)
    monkeypatch.setattr(sweep, "chunk_runner", lambda *a, **k: pytest.fail("the work started"))
    with pytest.raises(SystemExit):
        _sweep(out)
    assert f"{out / name}: is in the way of the sweep's results" in capsys.readouterr().err
    assert not (out / "chunks").exists()


def test_save_scenarios_naming_a_folder_is_refused_before_the_work(tmp_path, capsys):
    (tmp_path / "here").mkdir()
    with pytest.raises(SystemExit):
        _sweep(tmp_path / "out", "--save-scenarios", str(tmp_path / "here"))
    assert f"--save-scenarios {tmp_path / 'here'}: is a folder" in capsys.readouterr().err
    assert not (tmp_path / "out" / "summary.json").exists()


FLAGS = {
    "--seed 99999999999999999999999": (["--seed", "9" * 23], "--seed = 99999999999999999999999: expected an integer"),
    "--horizon 100000000000": (["--horizon", "100000000000"], "--horizon = 100000000000: expected an integer in"),
    "--seed of 5000 digits": (["--seed", "9" * 5000], "--seed = '99999"),
    "--chunk-size too large for the horizon": (
        ["--horizon", "1000000", "--chunk-size", "4096"],
        "--chunk-size 4096: a chunk's set-points would take",
    ),
}


@pytest.mark.parametrize("case", list(FLAGS))
def test_flags_that_would_overflow_are_refused_and_leave_nothing(tmp_path, capsys, case):
    extra, expected = FLAGS[case]
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as info:
        main(["sweep", "--n", "4", "--out", str(out), "--no-progress", *extra])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert expected in err, err
    assert len(err.splitlines()[-1]) < 400
    assert not (out / "chunks").exists()


def test_seeds_and_horizons_that_overflow_are_refused_by_tune_too(tmp_path, capsys):
    for extra, expected in ((["--seed", "9" * 23], "--seed = 9999"), (["--horizon", "9" * 12], "--horizon = 9999")):
        with pytest.raises(SystemExit):
            main(["tune", "--out", str(tmp_path / "t"), *extra])
        assert expected in capsys.readouterr().err


@pytest.mark.parametrize("out", ["/", "", "  "])
def test_the_root_folder_or_an_empty_name_as_out_is_refused(capsys, out):
    with pytest.raises(SystemExit) as info:
        main(["sweep", "--n", "2", "--out", out])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--out" in err and ("the root folder" in err or "expected a folder name" in err), err


def test_a_chunk_spoilt_after_it_was_written_fails_the_sweep_instead_of_ending_it_silently(
    tmp_path, monkeypatch, capsys
):
    from jaxmobman.eval import sweep

    real = sweep.write_chunk

    def spoilt(*args):
        path = real(*args)
        path.write_bytes(path.read_bytes()[:100])  # as a disk error between the write and the end
        return path

    monkeypatch.setattr(sweep, "write_chunk", spoilt)
    out = tmp_path / "d"
    with pytest.raises(SystemExit):
        _sweep(out)
    captured = capsys.readouterr()
    assert "went missing or bad after they were written; rerun with --resume" in captured.err
    assert "computing this chunk again" in captured.out
    assert not (out / "summary.json").exists()
