"""The controller daemon: CAN I/O, timing, deadline monitor, safety layer and watchdogs.

Pure parts (no I/O, injected clock): safety.py, watchdog.py, config.py. I/O and timing:
worker/ (the solver executors), loop.py (the 200 Hz loop), wire.py (DBC codec adapter), metrics.py,
logs.py, main.py (entry point, exit codes). systemd notification: sdnotify.py.
"""
