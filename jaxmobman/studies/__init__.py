"""Every study: importable, runnable, tested in-process."""
