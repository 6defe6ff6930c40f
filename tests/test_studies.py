"""Every study runs as `jaxmobman study NAME`, `python -m jaxmobman.studies.MODULE` and
`python experiments/NAME.py`, the same command line under three names."""

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from jaxmobman.apps.cli import main
from jaxmobman.studies import STUDIES, run_study

ROOT = Path(__file__).resolve().parent.parent


def test_every_study_has_a_command_line_and_an_experiment_shell():
    assert sorted(p.stem for p in (ROOT / "experiments").glob("*.py")) == sorted(STUDIES)
    for name, module in STUDIES.items():
        study = importlib.import_module(module)
        assert callable(study.main) and study.COMMAND.strip(), name
        assert f"from {module} import main" in (ROOT / "experiments" / f"{name}.py").read_text(), name


@pytest.mark.parametrize("name", sorted(STUDIES))
def test_each_study_prints_its_help_under_its_command_name(name, capsys):
    with pytest.raises(SystemExit) as info:
        main(["study", name, "--help"])
    out = capsys.readouterr().out
    assert info.value.code == 0 and out.startswith(f"usage: jaxmobman study {name} ") and "--out" in out


def test_a_study_refuses_a_bad_flag_by_name_and_an_unknown_study_is_named(capsys):
    with pytest.raises(SystemExit) as info:
        main(["study", "sim_to_sim", "--tiers", "kinematic,bullet"])
    assert info.value.code == 2 and "jaxmobman study sim_to_sim: error: --tiers: 'bullet'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:
        main(["study", "nothing"])
    assert info.value.code == 2 and "invalid choice: 'nothing'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="study 'nothing': expected one of"):
        run_study("nothing", [])


def test_python_dash_m_runs_a_study_under_its_module_name():
    run = subprocess.run(
        [sys.executable, "-m", "jaxmobman.studies.ablation", "--n", "0"], capture_output=True, text=True, cwd=ROOT
    )
    assert run.returncode == 2 and "python -m jaxmobman.studies.ablation: error: --n must be >= 1" in run.stderr
