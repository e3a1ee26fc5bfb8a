"""Zenoh bus: keys, session and codecs."""
