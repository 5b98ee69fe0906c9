"""The pure core: graphs, the consensus law of eq. (6), kinematics, formation transforms,
scenarios, topology, metrics and the in-process engines, on numpy.

No network, no processes, no clock: an engine's result is a function of its scenario. Two
things reach outside the package: :func:`.scenario.load_scenario` reads a scenario's TOML file
(the built-ins are package data), and a scenario with a ``python`` law imports the user's
module when it is parsed, adding the scenario file's directory to ``sys.path``
(:mod:`.userlaw`)."""
