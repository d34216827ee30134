"""Sensor input: recorded-sequence readers behind an explicit registry, and sensor playback."""
