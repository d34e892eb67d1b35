"""File and wire formats outside the bus: what other tools read (issue 27; issue 29 item 7 moves the rest here).

A shared layer, like the core: the viewer (the live Foxglove bridge), the field package (Foxglove recordings,
``aerotwin convert``) and the processor's tools (``aerotwin export --format rosbag2``) build their messages
here, so none of them imports another. It imports the contract and the core only; the Foxglove and ROS
libraries are imported where a function needs them (a base install without them still imports this package).

- :mod:`.frames`: the one TF tree (names from ``bus_schema.doc.TF_FRAMES``), poses as quaternions.
- :mod:`.foxglove`: Foxglove's well-known schemas (protobuf, from ``foxglove-sdk``) built from bus messages,
  :class:`~.foxglove.TiledCloud`, the map held per tile so each tile is one self-contained PointCloud, and
  :class:`~.foxglove.FoxgloveTap`, the Foxglove channels of a recording beside its msgpack ones.
- :mod:`.rosbag2`: a rosbag2 (MCAP storage, CDR) of PointCloud2, TFMessage and Path, written with ``rosbags``.
"""
