"""fleetwatch's bottom layer: the contract every other package shares (keys, messages and their codecs,
reports and features, configuration, geometry, the source interface, the one Zenoh session builder).

It imports nothing of fleetwatch above it (``tests/test_layers.py``); the CLI lives in ``fleetwatch/``.
"""

__version__ = "0.1.0"
