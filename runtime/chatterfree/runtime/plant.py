"""The plant seam: what moves the robots the world drives (shared by the world and every plant).

The world decides every tick's controls (the policy for robots without one, then the
actuator limits) and publishes the poses; the plant is what turns controls into poses. The
built-in one, ``chatterfree.world.plant.Integrator``, integrates the exact unicycle step of eq. (1) in the
world process, the same function as the in-process engines (so the trajectory hashes are
equal). Another plant (robots in the loop, a simulator) implements :class:`Plant`:

* ``subscriptions()``: its own inputs, declared with the world's and handled on the world's
  loop (its thread, no other). Their keys may lie outside ``chatterfree/<run>/`` (another
  system's topics); their tags must not be the world's. ``take(item)`` gets each sample and
  returns why it is refused (counted with the world's rejections), or None.
* ``missing()``: what tick 0 still waits for (e.g. ``odometry of robot 2``); the world starts
  tick 0 only once it is empty, and a start-up timeout names what is in it (exit 4).
* ``poses(k)``: the robots' poses of tick k, asked for as tick k's clock goes out.
* ``apply(k, applied)``: the applied (limited) controls of tick k, at its end; a robot that
  is out gets (0, 0).
* ``faults()``: the robots it cannot drive now, with the cause (say ``odometry_stale``); each
  is out from the next tick, exactly like a robot whose follower died, and rejoins once it
  is no longer listed and its controller speaks.
* ``report()``: its statistics for the world's report (under ``plant``), or None.
* ``stop(reason)``: the run is over (completed, a fault, an abort, a signal, the process
  leaving): called once, on every end, so that it can send zero commands.
"""

from __future__ import annotations

import numpy as np

from chatterfree.transport.link import Item

from .role import Sub

__all__ = ["Plant"]


class Plant:
    """A plant with no inputs of its own that is always ready and never faults; subclasses
    give at least :meth:`poses` and :meth:`apply`."""

    def subscriptions(self) -> list[Sub]:
        return []

    def take(self, item: Item) -> str | None:
        return None

    def missing(self) -> list[str]:
        return []

    def poses(self, k: int) -> np.ndarray:
        raise NotImplementedError

    def apply(self, k: int, applied: np.ndarray) -> None:
        raise NotImplementedError

    def faults(self) -> dict[int, str]:
        return {}

    def report(self) -> dict[str, object] | None:
        return None

    def stop(self, reason: str) -> None:
        """Called once, on every end of the run."""
