"""The world role: the tick master that drives every unicycle (in lockstep or on the wall
clock), through a plant that is by default the exact integrator."""
