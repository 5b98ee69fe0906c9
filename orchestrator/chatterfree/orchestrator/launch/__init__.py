"""Launching a run: the plan of role commands, the launcher of their processes (Swarm), the local
run and its watch, serve and compose, the credentials, and the run harness that the tools and the
tests use to run ``chatterfree run`` as a child process."""
