"""Flight logs: one MCAP file per run (lockstep, SITL or flight) that opens in Foxglove, read back into a
`Recording` for the figures and the metrics, and an optional live view of the same channels.

Modules: `schemas` (topics, message layouts, run metadata; no foxglove import), `frames` (the robot's
frame chain for /tf), `writer` (foxglove-sdk), `reader` (the `mcap` reader only), `protowire` (protobuf
decoding driven by the schema a log carries), `scene` (the robot's 3D shapes), `live` (the Foxglove
WebSocket server), `cli` (`companion plot` and `companion report`).

Nothing is imported here, so reading a log never loads the foxglove SDK.
"""
