"""``python -m fleetwatch``: the console script."""

import sys

from fleetwatch.cli import main

sys.exit(main())
