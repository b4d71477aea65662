"""Drivers for real robots behind the `Robot` protocol (`chi0.deploy.robots.robot`).

`piper` — AgileX Piper over CAN through `piper_sdk` (`pip install 'chi0[piper]'`), with its status and
limit reading in `piper_status` and the process guards (SIGTERM, thread exceptions, signals held during
the stop sequence) in `guards`; `piper_fake` — a fake Piper firmware on a python-can virtual channel for
tests and dry runs. A lab with another arm writes a class with `control_period`, `observe()`, `act()` (and `close()`); see docs/deploy.md.
"""
