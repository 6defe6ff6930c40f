"""The README's headline results, written from the committed records (``docs/records/``).

    python docs/headline.py           # rewrite the block between the README's headline markers
    python docs/headline.py --check   # exit 1 if the README's block is not what the records give

Each line names the page that renders the record's whole table, with its command, commit, machine
and date; ``tests/test_docs.py`` runs ``--check``, so a re-measured record shows in the README."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
README = DOCS.parent / "README.md"
START, END = "<!-- headline:start -->", "<!-- headline:end -->"


def _record(name: str) -> dict:
    return json.loads((DOCS / "records" / name).read_text())


def _rate(summary: dict, name: str) -> str:
    lo, hi = summary[f"{name}_ci95"]
    return f"{summary[f'{name}_rate']:.4f} [{lo:.4f}, {hi:.4f}]"


def _rows(record: dict) -> dict:
    return {row["label"]: row["summary"] for row in record["rows"]}


def throughput() -> str:
    r = _record("bench/throughput.json")
    same = r["controllers"]["paper-2006"]["env_steps_per_s"]
    return (
        f"- **Throughput**: the default controller's sweep program runs {r['env_steps_per_s'] / 1e6:.2f} M control "
        f"steps/s on {r['machine']['cores']} CPU cores; the paper's 2006 form {same / 1e6:.2f} M, "
        f"{r['ratio_vs_numpy']:.1f}x its NumPy transliteration on the same scenarios "
        "([benchmarks/throughput](docs/benchmarks/throughput.md))."
    )


def ablation() -> str:
    r = _record("ablation/ablation.json")
    rows = _rows(r)
    return (
        f"- **The fixes**: success on the same {r['n']:,} random scenarios, the 2006 form "
        f"{_rate(rows['2006 form'], 'success')}, every fix on {_rate(rows['all fixes'], 'success')} "
        "(95 % Wilson intervals; each fix alone and all but one in "
        "[concepts/fixes-and-ablation](docs/concepts/fixes-and-ablation.md))."
    )


def controllers() -> str:
    r = _record("controllers/comparison.json")
    cells = ", ".join(f"`{label}` {_rate(s, 'success')}" for label, s in _rows(r).items())
    return (
        f"- **The controllers** on the same {r['n']:,} scenarios, success: {cells} "
        "([concepts/controllers](docs/concepts/controllers.md))."
    )


def sim_to_sim() -> str:
    r = _record("sim_to_sim/report.json")
    tiers = r["tiers"]
    cells = ", ".join(f"{t} {tiers[t]['summary']['success_rate']:.4f}" for t in tiers)
    gap = ", ".join(
        f"{t} {tiers[t]['deviation']['scenario_max_median_m'] * 100:.1f} / "
        f"{tiers[t]['deviation']['scenario_max_p95_m'] * 100:.1f} cm"
        for t in tiers
        if "deviation" in tiers[t]
    )
    return (
        f"- **Sim-to-sim**: the same {r['n']:,} scenarios on each tier, success {cells}; a scenario's largest "
        f"end-effector deviation from the kinematic tier, median / p95: {gap} "
        "([benchmarks/sim-to-sim](docs/benchmarks/sim-to-sim.md))."
    )


def hardening() -> str:
    before, after = _record("hardening/probe_before.json"), _record("hardening/probe_after.json")

    def count(record, word):
        return sum(word in case["outcome"] for case in record["cases"].values())

    n = len(after["cases"])
    return (
        f"- **Hostile input**: of {n} hostile cases (crafted files, floods, bad flags), "
        f"{count(before, 'traceback')} ended in a traceback and {count(before, 'still running')} hung before the "
        f"hardening; after it, {count(after, 'traceback')} and {count(after, 'still running')} "
        "([benchmarks/hardening](docs/benchmarks/hardening.md))."
    )


def block() -> str:
    lines = [throughput(), ablation(), controllers(), sim_to_sim(), hardening()]
    return "\n".join([START, *lines, END])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the README is not up to date")
    args = parser.parse_args(argv)
    text = README.read_text()
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    new = head + block() + tail
    if args.check:
        if new != text:
            print("README.md: the headline results differ from the records; run `python docs/headline.py`")
            return 1
        return 0
    README.write_text(new)
    print(f"wrote the headline results of {README}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
