"""Zenoh transport: session configuration and the wire codec of every mori message."""
