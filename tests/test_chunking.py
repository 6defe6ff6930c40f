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
