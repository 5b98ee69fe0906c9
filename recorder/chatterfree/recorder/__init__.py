"""Recording a run: the recorder role, the trace builder and the MCAP log format."""
