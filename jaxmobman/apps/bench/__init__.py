"""Benchmarks shipped with the package (``jaxmobman bench``): throughput of the sweep program for
every controller, against a vectorised NumPy transliteration of the paper's 2006 form."""
