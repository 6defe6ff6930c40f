"""The chunk a sweep runs when none is given."""


def test_default_chunk_is_small_on_cpu_and_large_on_an_accelerator(monkeypatch):
    from jaxmobman.sim import batching as closed_loop

    # The CPU backend of these tests: a kinematic sweep streams its metrics, so its chunk is wide
    # at every horizon; the dynamics tiers keep the narrow chunk.
    assert closed_loop.default_chunk_size() == closed_loop.CPU_SWEEP_CHUNK == 1024
    for tier in ("mjx", "mujoco"):
        assert closed_loop.default_chunk_size(tier=tier) == closed_loop.DEFAULT_CHUNK["cpu"] == 256
    # Never wider than the sweep (rounded up to the devices): the rest would be padding.
    assert closed_loop.default_chunk_size(n=100) == closed_loop.round_chunk(100)
    assert closed_loop.default_chunk_size(n=5000) == 1024
    monkeypatch.setattr(closed_loop.jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(closed_loop.jax, "local_device_count", lambda: 2)
    assert closed_loop.default_chunk_size() == 2 * closed_loop.ACCELERATOR_CHUNK_PER_DEVICE
    assert closed_loop.default_chunk_size(tier="mjx") == 2 * closed_loop.ACCELERATOR_CHUNK_PER_DEVICE


def test_each_plant_runs_with_the_chunks_and_devices_its_capabilities_give(monkeypatch):
    import dataclasses

    import jax
    import pytest

    from jaxmobman.plants import Capabilities, KinematicPlant, MJXPlant, MujocoPlant, capabilities
    from jaxmobman.sim.batching import default_chunk_size, plant_chunking, round_chunk

    assert plant_chunking(KinematicPlant(), 4096) == (round_chunk(4096), None)  # every device, any width
    assert plant_chunking(MJXPlant(), 4096) == (512 * jax.local_device_count(), None)  # capped per device
    assert plant_chunking(MujocoPlant(), 100) == (round_chunk(100), jax.local_devices()[:1])  # host callbacks
    for tier, plant in (("kinematic", KinematicPlant()), ("mjx", MJXPlant()), ("mujoco", MujocoPlant())):
        assert capabilities(tier) == plant.capabilities
        assert default_chunk_size(tier=tier) == default_chunk_size(plant=plant)
    assert (MJXPlant.capabilities.gradient_mode, MujocoPlant.capabilities.gradient_mode) == ("forward", None)

    # A user's plant says what it can do, and the runners read that, not its name.
    @dataclasses.dataclass(frozen=True)
    class Callback(KinematicPlant):
        capabilities = Capabilities(gradient_mode=None, host_callback=True, max_batch_per_device=8)

    assert plant_chunking(Callback(), 4096) == (8 * jax.local_device_count(), jax.local_devices()[:1])
    with pytest.raises(ValueError, match="gradient_mode = 'sideways'"):
        Capabilities(gradient_mode="sideways")
    with pytest.raises(ValueError, match="tier = 'bullet'"):
        capabilities("bullet")
