"""Every study: importable, runnable, tested in-process.

Each study's command line is the ``main(argv, prog)`` of its module, run by ``jaxmobman study NAME``,
``python -m jaxmobman.studies.MODULE`` or ``python experiments/NAME.py`` (a thin wrapper)."""

#: ``jaxmobman study NAME``: the module whose ``main`` runs it.
STUDIES = {
    "ablation": "jaxmobman.studies.ablation",
    "compare_controllers": "jaxmobman.studies.compare",
    "scenario_gradients": "jaxmobman.studies.gradient_spread",
    "sim_to_sim": "jaxmobman.studies.sim_to_sim",
    "tune_compare": "jaxmobman.studies.tuning_seeds",
    "tune_controllers": "jaxmobman.studies.tune_controllers",
}


def run_study(name: str, argv: list[str]) -> int:
    """Run the study ``name`` (a key of :data:`STUDIES`) with its command-line arguments ``argv``."""
    import importlib

    if name not in STUDIES:
        raise ValueError(f"study {name!r}: expected one of {sorted(STUDIES)}")
    return importlib.import_module(STUDIES[name]).main(argv, prog=f"jaxmobman study {name}")
