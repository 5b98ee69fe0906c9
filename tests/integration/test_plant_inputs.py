"""A role's inputs on keys outside its run (a plant reads another system's topics), over real
Zenoh on loopback: declared with the run's own, taken by the role's loop, bounded."""

from __future__ import annotations

import time
import uuid

import pytest

from chatterfree.runtime.inputs import Inputs
from chatterfree.runtime.role import Sub
from chatterfree.transport import keys
from chatterfree.transport.link import Link
from chatterfree.transport.session import free_tcp_endpoint, open_session

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


def test_samples_on_a_foreign_key_and_on_the_run_arrive_through_one_recv():
    run, endpoint = "t" + uuid.uuid4().hex[:12], free_tcp_endpoint()
    outside = f"plant{uuid.uuid4().hex[:6]}/robot1/odom"
    router = Link(open_session(mode="router", listen=[endpoint]), run)
    other = open_session(mode="client", connect=[endpoint])
    try:
        inputs = Inputs(router).declare([Sub(keys.inject(run), "inject", "watch"), Sub(outside, "odom", "ring", capacity=4)])
        pub = other.declare_publisher(outside)
        end = time.monotonic() + 20.0
        got: list[bytes] = []
        n = 0
        while len(got) < 3 and time.monotonic() < end:  # a subscription needs a moment to reach the router
            n += 1
            pub.put(b"pose %d" % n)
            item = inputs.recv(None, time.monotonic() + 0.2)
            if item is not None:
                assert item.tag == "odom" and item.key == outside
                got.append(item.payload)
        assert len(got) == 3 and got == sorted(got, key=lambda p: int(p.split()[1])), got
        ring = inputs.outside[0].queue
        for m in range(10):  # while nobody takes them, the ring keeps the newest four
            pub.put(b"burst %d" % m)
        while (not ring or ring[-1].payload != b"burst 9") and time.monotonic() < end:
            time.sleep(0.01)
        assert [it.payload for it in inputs.drain()] == [b"burst %d" % m for m in range(6, 10)]
        assert inputs.dropped_outside >= 6
    finally:
        other.close()
        router.close()
