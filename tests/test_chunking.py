"""The chunk a sweep runs when none is given."""


def test_default_chunk_is_small_on_cpu_and_large_on_an_accelerator(monkeypatch):
    from jaxmobman import closed_loop

    assert closed_loop.default_chunk_size() == 256  # the CPU backend of these tests
    monkeypatch.setattr(closed_loop.jax, "default_backend", lambda: "gpu")
    monkeypatch.setattr(closed_loop.jax, "local_device_count", lambda: 2)
    assert closed_loop.default_chunk_size() == 2 * closed_loop.ACCELERATOR_CHUNK_PER_DEVICE
