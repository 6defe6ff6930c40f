"""The ``record`` directive: a table rendered from a committed JSON record in ``docs/records/``,
headed by what made it (the record's ``command``, ``commit`` or ``tree``, ``machine`` and ``date``).

A record is a JSON object holding those keys and its data; the directive names the record, the key
of its rows (an object of objects, a list of objects, or ``.``: the record itself as one row) and
the columns to show::

    ```{record} hardening/probe_after.json
    :rows: cases
    :columns: outcome, seconds
    :key: case
    ```

A column ``rate(summary.success)`` shows the rate ``summary.success_rate`` with its 95 % interval
``summary.success_ci95``; ``:headers:`` names the columns (default: the column specs); ``:require: KEY`` keeps only the
rows that hold ``KEY``.

A record missing one of the provenance keys, a row key or a column fails the build (the site is
built with warnings as errors), so a table can never show numbers its record does not hold."""

from __future__ import annotations

import json
from pathlib import Path
from typing import ClassVar

from docutils import nodes
from docutils.parsers.rst import Directive, directives
from sphinx.util import logging

LOG = logging.getLogger(__name__)
RECORDS = Path(__file__).resolve().parent.parent / "records"
PROVENANCE = ("command", "machine", "date")


def _cell(value) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, float):
        return f"{value:,.0f}" if abs(value) >= 1e4 else f"{value:.4g}"
    if isinstance(value, (dict, list)):
        return json.dumps(value, separators=(", ", ": "))
    return str(value)


def _lookup(data, path: str):
    for part in path.split("."):
        if not isinstance(data, dict) or part not in data:
            raise KeyError(path)
        data = data[part]
    return data


def _column(row, spec: str) -> str:
    if spec.startswith("rate(") and spec.endswith(")"):
        path = spec[5:-1]
        rate, (lo, hi) = _lookup(row, f"{path}_rate"), _lookup(row, f"{path}_ci95")
        return f"{rate:.4f} [{lo:.4f}, {hi:.4f}]"
    return _cell(_lookup(row, spec))


def load(name: str) -> dict:
    """The record ``docs/records/<name>``, checked for its provenance."""
    path = RECORDS / name
    record = json.loads(path.read_text())
    missing = [k for k in PROVENANCE if k not in record]
    if "commit" not in record and "tree" not in record:
        missing.append("commit")
    if missing:
        raise ValueError(f"{path}: the record lacks {', '.join(missing)}")
    return record


class RecordDirective(Directive):
    required_arguments = 1
    option_spec: ClassVar[dict] = {
        "rows": directives.unchanged_required,
        "columns": directives.unchanged_required,
        "key": directives.unchanged,
        "headers": directives.unchanged,
        "require": directives.unchanged,
    }

    def run(self):
        name = self.arguments[0]
        try:
            record = load(name)
            rows = [record] if self.options["rows"] == "." else _lookup(record, self.options["rows"])
            columns = [c.strip() for c in self.options["columns"].split(",") if c.strip()]
            if isinstance(rows, dict):
                items = list(rows.items())
            else:  # a list of rows, each labelled by its "label" when it has one
                items = [(row.get("label") if isinstance(row, dict) else None, row) for row in rows]
            if "require" in self.options:  # only the rows holding this key (a tier compared to the reference)
                items = [(label, row) for label, row in items if self.options["require"] in row]
            key = self.options.get("key")
            names = [h.strip() for h in self.options.get("headers", "").split(",") if h.strip()] or columns
            if len(names) != len(columns):
                raise ValueError(f":headers: names {len(names)} columns, :columns: {len(columns)}")
            header = ([key] if key else []) + names
            body = []
            for label, row in items:
                cells = [label] if key else []
                for column in columns:
                    cells.append(_column(row, column))
                body.append(cells)
        except (OSError, ValueError, KeyError) as error:
            message = f"record {name}: {error!r}"
            LOG.warning(message, location=(self.state.document.settings.env.docname, self.lineno))
            return [nodes.error(None, nodes.paragraph(text=message))]
        self.state.document.settings.env.note_dependency(str(RECORDS / name))
        where = record.get("commit") or record.get("tree")
        caption = nodes.paragraph()
        caption += nodes.Text("From the record ")
        caption += nodes.literal(text=f"docs/records/{name}")
        caption += nodes.Text(": ")
        caption += nodes.literal(text=record["command"])
        machine = record["machine"]
        if isinstance(machine, dict):  # the throughput bench's own description of the machine
            machine = f"{machine.get('cores')} cores ({machine.get('cpu')})"
        caption += nodes.Text(f" at {where}, on {machine}, {record['date']}.")
        return [caption, _table(header, body)]


def _table(header: list[str], body: list[list[str]]) -> nodes.table:
    table = nodes.table(classes=["record-table"])
    group = nodes.tgroup(cols=len(header))
    table += group
    for _ in header:
        group += nodes.colspec(colwidth=1)
    head = nodes.thead()
    group += head
    head += _row(header)
    tbody = nodes.tbody()
    group += tbody
    for cells in body:
        tbody += _row(cells)
    return table


def _row(cells) -> nodes.row:
    row = nodes.row()
    for text in cells:
        entry = nodes.entry()
        entry += nodes.paragraph(text=str(text))
        row += entry
    return row


def setup(app):
    app.add_directive("record", RecordDirective)
    return {"parallel_read_safe": True, "version": "1"}
