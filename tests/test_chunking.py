"""The chunk a sweep runs when none is given."""


def test_default_chunk_is_small_on_cpu_and_large_on_an_accelerator(monkeypatch):
    from jaxmobman import closed_loop

    assert closed_loop.default_chunk_size() == 256  # the CPU backend of these tests
    # With the horizon known, CPU chunks hold about CPU_CHUNK_STEPS scenario-steps, within the range.
    assert closed_loop.default_chunk_size(2000) == 1024
    assert closed_loop.default_chunk_size(6000) == 2048000 // 6000 == 341
    assert closed_loop.default_chunk_size(20000) == 256 and closed_loop.default_chunk_size(50) == 1024
    for tier in ("mjx", "mujoco"):  # the dynamics tiers keep the narrow chunk
        assert closed_loop.default_chunk_size(2000, tier=tier) == 256
    # Never wider than the sweep (rounded up to the devices): the rest would be padding.
    assert closed_loop.default_chunk_size(2000, n=100) == closed_loop._round_chunk(100)
    monkeypatch.setattr(closed_loop.jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(closed_loop.jax, "local_device_count", lambda: 2)
    assert closed_loop.default_chunk_size() == 2 * closed_loop.ACCELERATOR_CHUNK_PER_DEVICE
    assert closed_loop.default_chunk_size(2000) == 2 * closed_loop.ACCELERATOR_CHUNK_PER_DEVICE
