"""Experimental simulation work that is NOT registered as a task.

Nothing in chi0 imports this package; import its modules explicitly. `towel` holds the
flexcomp towel scene and scripted fold expert measured for issue 18 section 1 (see
docs/sim.md, "Experimental: towel_fold"). It stays here until its expert meets the task bar
(success >= 90 % from default, recovery >= 70 % per failure family) and it is wired into
make_env, collect/replay, mirroring and heuristic DAgger.
"""
