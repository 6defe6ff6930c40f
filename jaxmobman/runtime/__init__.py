"""Devices, compile cache, compiled programs, distributed runs, locks, safe and atomic files."""
