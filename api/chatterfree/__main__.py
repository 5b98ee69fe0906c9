from chatterfree.orchestrator.cli import entry

entry()
