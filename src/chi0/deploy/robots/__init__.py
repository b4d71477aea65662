"""Hardware: the `Robot` protocol and the drivers behind it.

`robot` — the `Robot` protocol the control loop drives, `KinematicRobot` (no physics: dry runs and
benchmarks) and `make_robot(spec)` (`sim:` robots are `chi0.sim.SimRobot`, loaded on use); `cameras` —
camera specs and readers (devices opened with PyAV, a synthetic `fake`).

`piper` — AgileX Piper over CAN through `piper_sdk` (`pip install 'chi0[piper]'`), with its status and
limit reading in `piper_status` and the process guards (SIGTERM, thread exceptions, signals held during
the stop sequence) in `guards`; `piper_fake` — a fake Piper firmware on a python-can virtual channel for
tests and dry runs. A lab with another arm writes a class with `control_period`, `observe()`, `act()` (and `close()`); see docs/deploy.md.
"""
