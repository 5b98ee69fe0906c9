"""``chatterfree chaos``: a co-simulation under a seeded random fault schedule, then its invariants.

:mod:`.schedule` draws the schedule from a seed (pure), :mod:`.execute` applies it to a running
swarm and records what it did, :mod:`.verdict` checks the invariants on the schedule, what was
done and the run's summary (pure), and :mod:`.command` is the CLI. The exact-replay invariant
uses ``chatterfree reproduce`` (:mod:`..reproduce`).
"""
