"""chatterfree.agents"""
