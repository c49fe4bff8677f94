"""fleetwatch's composition root: the ``fleetwatch`` command and ``fleetwatch up``.

The only package that may import every other one (``tests/test_layers.py`` holds the table): it builds
the pieces — sources, sessions, pipelines — and hands them to the libraries below, which never reach up.
"""

from fleet import __version__

__all__ = ["__version__"]
