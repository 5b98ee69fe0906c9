"""chatterfree.world"""
