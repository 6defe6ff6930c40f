"""The README and the documentation's records: the headline results are those of the records, every
record says what made it, the README stays short and its Python example runs."""

import importlib.util
import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"


def _module(path: Path):
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_readme_is_short_and_starts_with_the_two_commands():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 200, len(lines)
    block = lines[lines.index("```bash") + 1 : lines.index("```")]
    assert [line.split()[:2] for line in block] == [["make", "demo"], ["make", "test"]]


def test_the_headline_results_are_those_of_the_records(capsys):
    headline = _module(DOCS / "headline.py")
    assert headline.main(["--check"]) == 0, capsys.readouterr().out
    # Each headline's numbers come from its record: a changed record changes the README's block.
    record = json.loads((DOCS / "records" / "ablation" / "ablation.json").read_text())
    success = {row["label"]: row["summary"]["success_rate"] for row in record["rows"]}
    assert f"{success['all fixes']:.4f}" in headline.ablation()
    assert f"{success['2006 form']:.4f}" in headline.ablation()


def test_every_record_says_what_made_it():
    sys.path.insert(0, str(DOCS / "_ext"))
    try:
        records = _module(DOCS / "_ext" / "records.py")
    finally:
        sys.path.remove(str(DOCS / "_ext"))
    paths = sorted((DOCS / "records").rglob("*.json"))
    assert len(paths) >= 6
    for path in paths:
        record = records.load(str(path.relative_to(DOCS / "records")))
        assert record["command"] and record["date"], path


def test_a_record_without_its_command_is_refused(tmp_path, monkeypatch):
    records = _module(DOCS / "_ext" / "records.py")
    monkeypatch.setattr(records, "RECORDS", tmp_path)
    (tmp_path / "x.json").write_text(json.dumps({"commit": "abc", "machine": "m", "date": "d"}))
    with pytest.raises(ValueError, match="lacks command"):
        records.load("x.json")
    row = {"summary": {"success_rate": 0.5, "success_ci95": [0.25, 0.75]}}
    assert records._column(row, "rate(summary.success)") == "0.5000 [0.2500, 0.7500]"
    with pytest.raises(KeyError):
        records._column(row, "rate(summary.collision)")


def test_a_stamp_names_the_command_commit_machine_and_date():
    from jaxmobman.runtime.provenance import command, stamp

    record = stamp({"value": 1}, command(["", "--n", "4", "--out", "a b"], program="python experiments/x.py"))
    assert record["command"] == "python experiments/x.py --n 4 --out 'a b'"
    assert re.fullmatch(r"[0-9a-f]{7,40}(-dirty)?|unknown", record["commit"])
    assert "cores" in record["machine"] and re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", record["date"])
    assert record["value"] == 1


@pytest.mark.slow  # a rollout, a batch of 256, a gradient through a rollout, the QP: about a minute
def test_the_readme_python_example_runs():
    text = (ROOT / "README.md").read_text()
    (code,) = re.findall(r"```python\n(.*?)```", text, re.S)
    namespace: dict = {}
    exec(compile(code, "README.md", "exec"), namespace)
    import numpy as np

    assert np.isfinite(np.asarray(namespace["traj"].xi)).all()
    assert namespace["trajs"].xi.shape[0] == 256
    leaves = [np.asarray(x) for x in __import__("jax").tree.leaves(namespace["grad"])]
    assert all(np.isfinite(x).all() for x in leaves) and any(np.any(x != 0) for x in leaves)
