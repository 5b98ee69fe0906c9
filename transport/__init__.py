"""chatterfree.transport: the only package that touches Zenoh and msgpack.

* :mod:`.wire`    - msgpack wire format, strict decoders (pure, no Zenoh);
* :mod:`.keys`    - key expressions under ``chatterfree/<run_id>/``;
* :mod:`.session` - opening sessions (router/client/peer) with safe defaults;
* :mod:`.bus`     - :class:`Bus`, one session + one inbox queue per process.
"""

from . import keys, wire
from .bus import DELETE, PUT, Bus, Item
from .session import TransportError, build_config, free_tcp_endpoint, open_session
from .wire import WireError, decode, encode

__all__ = [
    "keys", "wire", "Bus", "Item", "PUT", "DELETE", "TransportError", "build_config",
    "free_tcp_endpoint", "open_session", "WireError", "decode", "encode",
]
