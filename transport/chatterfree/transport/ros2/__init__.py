"""ROS 2 without ROS: the rmw_zenoh wire contract, CDR for the few messages we speak, and Zenoh I/O.

* :mod:`.rmw`      - rmw_zenoh data keys, liveliness tokens, QoS strings, GIDs, the 33-byte
  attachment; the DDS bridge's keys (pure, no Zenoh);
* :mod:`.typesupport` - type names and RIHS01 hashes per distro, from rosbags' typestores;
* :mod:`.cdr`      - precompiled CDR encoders and decoders of Twist, Odometry, TFMessage and
  Clock (pure, checked byte for byte against rosbags);
* :mod:`.messages` - the ROS 2 messages of one tick of a run (frames, sim time);
* :mod:`.node`     - a ROS 2 node on a Zenoh session: tokens, publishers with attachments,
  subscribers that count foreign samples by reason.

Importing this package imports nothing else; rosbags and xxhash are the ``[ros2]`` extra.
"""
