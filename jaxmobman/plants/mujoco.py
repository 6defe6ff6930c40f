"""The dynamics tier on C MuJoCo: ``mujoco.rollout`` from a ``jax.pure_callback``."""

from __future__ import annotations

import collections
import dataclasses
import os
import queue
from functools import cached_property
from typing import ClassVar

import jax
import numpy as np

from jaxmobman.model.robot import Robot
from jaxmobman.plants.kinematic import u_to_actuators
from jaxmobman.plants.physical import PhysicalPlantBase, PhysicsState
from jaxmobman.plants.protocol import Capabilities, PlantOutput


@dataclasses.dataclass(frozen=True)
class MujocoPlant(PhysicalPlantBase):
    """Dynamics tier on C MuJoCo: ``mujoco.rollout`` advances the whole batch one control period
    per call, from a ``jax.pure_callback`` in the rollout's scan.

    Under ``vmap`` the callback receives every scenario of the batch at once and rolls them out on
    ``threads`` threads (None: every core of this process). Run it on one JAX device (the sweep
    does): callbacks from several devices' programs would take turns on the GIL. The controller
    stays jitted JAX; the physics runs in float64. Not differentiable.
    """

    threads: int | None = None
    name: str = "mujoco"
    #: C MuJoCo's physics, called back from JAX: not differentiable, one JAX device, not exportable.
    capabilities: ClassVar[Capabilities] = Capabilities(gradient_mode=None, host_callback=True)
    _force_sensors: ClassVar[bool] = True

    def __post_init__(self):
        super().__post_init__()
        if self.threads is not None and not (isinstance(self.threads, int) and self.threads >= 1):
            raise ValueError(f"MujocoPlant.threads = {self.threads!r}: expected an integer >= 1 or None")

    @cached_property
    def _runners(self) -> dict[int, queue.SimpleQueue]:
        """Idle ``(mujoco.rollout.Rollout, [MjData])`` pairs; a callback takes one and puts it back.

        (Not thread-local storage: XLA calls back from its own worker threads, whose Python thread
        state, and any thread-local object with it, is torn down after every call.)
        """
        return collections.defaultdict(queue.SimpleQueue)

    @cached_property
    def _state_layout(self) -> tuple[int, int, int]:
        """Size of a FULLPHYSICS state and the offsets of qpos and qvel in it (checked on markers)."""
        import mujoco

        m = self.mj_model
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        d = mujoco.MjData(m)
        d.qpos[:] = 1000 + np.arange(m.nq)
        d.qvel[:] = 2000 + np.arange(m.nv)
        state = np.empty(mujoco.mj_stateSize(m, spec))
        mujoco.mj_getState(m, d, state, spec)
        p = int(np.flatnonzero(state == 1000)[0])
        v = int(np.flatnonzero(state == 2000)[0])
        assert np.array_equal(state[p : p + m.nq], d.qpos) and np.array_equal(state[v : v + m.nv], d.qvel)
        return state.size, p, v

    def _threads(self, batch: int) -> int:
        """Worker threads for a batch (0: on the calling thread, for a single robot)."""
        if batch <= 1:
            return 0
        if self.threads is not None:
            return self.threads
        return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)

    def _new_runner(self, threads: int):
        import mujoco
        from mujoco import rollout

        data = [mujoco.MjData(self.mj_model) for _ in range(max(threads, 1))]
        return rollout.Rollout(nthread=threads), data

    def _host_step(self, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray, n: int):
        """Advance every scenario ``n`` physics steps (leading axes are the batch)."""
        m = self.mj_model
        batch = qpos.shape[:-1]
        qpos, qvel, ctrl = (np.array(x) for x in (qpos, qvel, ctrl))  # host copies
        qpos2 = np.asarray(qpos, np.float64).reshape(-1, m.nq)
        qvel2 = np.asarray(qvel, np.float64).reshape(-1, m.nv)
        size, p, v = self._state_layout
        initial = np.zeros((qpos2.shape[0], size))
        initial[:, p : p + m.nq] = qpos2
        initial[:, v : v + m.nv] = qvel2
        control = np.repeat(np.asarray(ctrl, np.float64).reshape(-1, 1, m.nu), n, axis=1)
        threads = self._threads(initial.shape[0])
        idle = self._runners[threads]
        try:
            runner, data = idle.get_nowait()
        except queue.Empty:
            runner, data = self._new_runner(threads)
        try:
            states, forces = runner.rollout(m, data, initial, control, nstep=n)
        finally:
            idle.put((runner, data))
        last = states[:, -1]
        ratio = np.max(np.abs(forces) / self.torque_limits[None, None], axis=(1, 2))
        return (
            last[:, p : p + m.nq].reshape(*batch, m.nq).astype(qpos.dtype),
            last[:, v : v + m.nv].reshape(*batch, m.nv).astype(qpos.dtype),
            ratio.reshape(batch).astype(qpos.dtype),
        )

    def step(self, robot: Robot, state: PhysicsState, u: jax.Array, dt: float) -> tuple[PhysicsState, PlantOutput]:
        """Hold the servo references of ``u`` (4,) for one control period ``dt`` [s] (C MuJoCo)."""
        n = self.substeps(dt)
        del robot  # the plant's own robot maps u to the actuators, as it built the physics
        ctrl = u_to_actuators(self.robot, u).astype(state.qpos.dtype)
        shapes = (
            jax.ShapeDtypeStruct(state.qpos.shape, state.qpos.dtype),
            jax.ShapeDtypeStruct(state.qvel.shape, state.qvel.dtype),
            jax.ShapeDtypeStruct((), state.qpos.dtype),
        )
        qpos, qvel, ratio = jax.pure_callback(
            lambda a, b, c: self._host_step(a, b, c, n),
            shapes,
            state.qpos,
            state.qvel,
            ctrl,
            vmap_method="broadcast_all",
        )
        return self._finish(state, qpos, qvel, state.warmstart, ratio)
