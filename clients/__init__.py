"""fleet-fdi clients: Python API client, the ``fdi`` CLI, Zenoh helpers."""
