"""Exit codes of every chatterfree command (documented in the README)."""

OK = 0
INTERNAL = 1  # a bug: please report it
BAD_INPUT = 2  # bad arguments, scenario file or command; nothing was run
DEGRADED = 3  # the run finished, but with faults (dead or stalled robots, missed controls)
ABORTED = 4  # the run could not finish: a core process died, start-up timed out
INTERRUPTED = 5  # stopped by SIGINT / SIGTERM


class UsageError(Exception):
    """Bad input from the user; printed as one line, exit code 2."""


class RunAborted(Exception):
    """The run could not be completed; exit code 4."""
