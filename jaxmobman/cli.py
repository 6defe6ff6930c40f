"""The ``jaxmobman`` command's entry point, kept at this path for the console script
(``jaxmobman.cli:entry``) and ``python -m jaxmobman.cli``. The command lives in :mod:`jaxmobman.apps.cli`,
the runtime set-up in :mod:`jaxmobman.runtime.devices`."""

from jaxmobman.apps.cli import build_parser, entry, main
from jaxmobman.runtime.devices import configure_host_devices, configure_runtime, configure_xla_for_mjx

__all__ = ["build_parser", "configure_host_devices", "configure_runtime", "configure_xla_for_mjx", "entry", "main"]

if __name__ == "__main__":
    entry()
