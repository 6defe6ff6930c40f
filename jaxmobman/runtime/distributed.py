"""Sweeps across processes and hosts on ``jax.distributed``, results gathered over JAX's collectives.

Every process runs the chunks of its part (chunk ``i`` goes to process ``i mod P``) on its own
local devices, with the same single-device program as a one-process sweep, so every scenario's
metrics are the same bits. Then the metrics of every chunk are gathered to every process with
``jax.experimental.multihost_utils.process_allgather`` (Gloo on CPU) and process 0 writes
``summary.json`` and ``metrics.npz``: the hosts need no shared file system. Each process keeps
the chunks it finished in its own ``--out/chunks/`` until the end, so ``--resume`` works per host.

The coordinator address, the process count and this process's id come from the command line
(``--coordinator``, ``--num-processes``, ``--process-id``) or, with ``--distributed`` alone, from
the cluster environment as ``jax.distributed.initialize`` reads it (SLURM, Open MPI, ...).
"""

from __future__ import annotations

import math

import numpy as np


def initialize(coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None):
    """Join the job (before JAX runs anything); returns ``(process index, process count)``.

    With no arguments the cluster environment says where the coordinator is; otherwise all three
    are needed. Raises ValueError naming what is missing or wrong.
    """
    given = {"coordinator": coordinator, "num_processes": num_processes, "process_id": process_id}
    if any(v is not None for v in given.values()):
        missing = [k for k, v in given.items() if v is None]
        if missing:
            raise ValueError(f"distributed: {missing} missing; give --coordinator, --num-processes and --process-id")
        if ":" not in coordinator:
            raise ValueError(f"--coordinator = {coordinator!r}: expected HOST:PORT")
        if not (isinstance(num_processes, int) and num_processes >= 1):
            raise ValueError(f"--num-processes = {num_processes!r}: expected an integer >= 1")
        if not (isinstance(process_id, int) and 0 <= process_id < num_processes):
            raise ValueError(f"--process-id = {process_id!r}: expected an integer in [0, {num_processes})")
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=coordinator, num_processes=num_processes, process_id=process_id)
    return jax.process_index(), jax.process_count()


def gather_chunks(spans: list[tuple[int, int]], index: int, count: int, mine: dict, size: int) -> dict:
    """Every chunk's results, from the chunks each process holds.

    Args:
      spans: every chunk's ``(start, stop)``, in order; process ``p`` holds ``spans[p::count]``.
      index, count: this process and the process count.
      mine: ``{(start, stop): {name: array}}`` for this process's chunks.
      size: rows to pad each chunk to (the chunk size), so every process sends one shape.

    Returns:
      ``{(start, stop): {name: array}}`` for every span (on every process).
    """
    from jax.experimental import multihost_utils

    if len(spans) < count:
        raise ValueError(f"{len(spans)} chunks for {count} processes: every process needs one (a smaller --chunk-size)")
    per_process = math.ceil(len(spans) / count)
    template = next(iter(mine.values()))
    fields = {name: (np.asarray(a).shape[1:], np.asarray(a).dtype) for name, a in template.items()}
    batch = {}
    for name, (shape, dtype) in fields.items():
        block = np.zeros((per_process, size, *shape), dtype)
        for j, span in enumerate(spans[index::count]):
            rows = mine[span][name]
            block[j, : len(rows)] = rows
        batch[name] = block
    gathered = multihost_utils.process_allgather(batch)  # (count, per_process, size, ...)
    out = {}
    for p in range(count):
        for j, (start, stop) in enumerate(spans[p::count]):
            out[(start, stop)] = {name: np.asarray(gathered[name][p, j, : stop - start]) for name in fields}
    return out
