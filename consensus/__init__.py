"""chatterfree.consensus"""
