"""Every notebook runs top to bottom at a small size (errors fatal, with a timeout)."""

import json
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"

#: The small sizes of each notebook, shared with the documentation build (docs/conf.py).
SMALL = json.loads((NOTEBOOKS / "small_sizes.json").read_text())


def test_every_notebook_is_listed_and_stored_without_outputs():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == sorted(SMALL)
    for name in SMALL:
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        assert any("parameters" in c.metadata.get("tags", []) for c in nb.cells), name
        assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), name


#: Notebooks run only by ``make test-slow`` (what they call is tested in the default suite too).
SLOW = {"gain_tuning.ipynb", "dynamics_gap.ipynb", "success_statistics.ipynb"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW else n for n in sorted(SMALL)])
@pytest.mark.notebook
def test_notebook_runs_at_small_size(tmp_path, monkeypatch, name):
    for key, value in SMALL[name].items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("JAXMOBMAN_NB_OUT", str(tmp_path))
    monkeypatch.setenv("JAXMOBMAN_NB_TUNE_DIR", str(tmp_path))
    monkeypatch.setenv("JAXMOBMAN_NB_STUDY_DIR", str(tmp_path / "study"))
    monkeypatch.setenv("JAXMOBMAN_NB_CONTROLLERS_DIR", str(tmp_path / "controllers"))
    monkeypatch.setenv("JAXMOBMAN_NB_PARETO_DIR", str(tmp_path / "pareto"))
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    timeout = 900 if name == "gain_tuning.ipynb" else 240  # its study cell compiles every method twice
    client = NotebookClient(
        nb, timeout=timeout, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    client.execute()
    images = sum(1 for c in nb.cells for o in c.get("outputs", []) if "image/png" in o.get("data", {}))
    assert images >= 2, f"{name}: expected figures, got {images}"
