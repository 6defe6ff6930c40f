"""``python benchmarks/throughput.py``: the same as ``jaxmobman bench`` (see jaxmobman/bench/throughput.py)."""

import sys

from jaxmobman.bench.throughput import main
from jaxmobman.cli import configure_host_devices

if __name__ == "__main__":
    configure_host_devices()
    sys.exit(main())
