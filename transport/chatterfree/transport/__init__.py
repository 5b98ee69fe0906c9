"""Transport: the only package that touches Zenoh; keys and the typed msgpack wire format.

* :mod:`.wire`      - the message kinds, each declared once, their encoder and strict decoders (pure, no Zenoh);
* :mod:`.wiretypes` - the field types those declarations use: decode check, constructor conversion, JSON Schema;
* :mod:`.wiredoc`   - ``docs/wire.md`` and the packaged JSON Schema, generated from the key and wire tables;
* :mod:`.keys`      - key expressions under ``chatterfree/<run_id>/`` and the table of who publishes and reads each;
* :mod:`.session`   - opening sessions (router/client/peer) with safe defaults;
* :mod:`.link`      - :class:`~.link.Link`, one session of one process: channels, watches, publishers, deadlines.

Importing this package imports nothing else: ``wire`` and ``keys`` stay usable without Zenoh.
"""
