"""chatterfree.orchestrator"""
