"""The drawing library: one style, the figures, the Foxglove channels and the Rerun scene of a run."""
