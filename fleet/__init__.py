"""fleetwatch's shared package: the wire contract, configuration, geometry and the CLI."""

__version__ = "0.1.0"
