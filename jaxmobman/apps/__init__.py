"""Applications: the command line, live teleoperation, the throughput bench."""
