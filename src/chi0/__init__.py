"""chi0: the χ0 (KAI0) recipe for robust dual-arm manipulation.

Layers, each importing only layers below it (docs/DESIGN.md lists every edge):

    keys, observation, utils     the vocabulary, the observation (both key conventions, its checks),
                                 the plumbing: below everything
    data, policy                 LeRobot datasets; the flow-matching chunk policy
    sim, train                   the simulated benchmark (on data; knows no policy); the trainer
    arithmetic, advantage        pillars that train (on train, policy, data)
    deploy, dagger               episodes on robots (policy, sim); DAgger collection (sim, data)
    eval                         trials in the simulator (deploy, sim, data)
    recipe, cli                  the whole χ0 pipeline; thin commands over any layer

This module holds only `__version__` and imports nothing, so any layer may read it (utils/results.py
stamps it into every result).
"""

__version__ = "0.1.0"
