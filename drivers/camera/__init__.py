"""A real camera behind the bus: `cell camera` serves `camera/capture` as the sim does.

`sources` reads frames from an OpenCV device, a stream, a video file or a photo folder;
`peer` is the Zenoh peer that answers captures with them, each with the flange pose of
its moment (from `robot/state`) or a fixed mount's pose. Nothing here knows a simulator.
"""
