"""``python benchmarks/throughput.py``: the same as ``jaxmobman bench`` (see jaxmobman/apps/bench/throughput.py)."""

import sys

from jaxmobman.apps.bench.throughput import main
from jaxmobman.runtime.devices import configure_host_devices

if __name__ == "__main__":
    configure_host_devices()
    sys.exit(main())
