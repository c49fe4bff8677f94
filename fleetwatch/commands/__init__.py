"""The commands that join the bus: each ``configure(parser)`` / ``run(args) -> int`` pair is argparse at the
edge around an importable, typed ``main(conf, ...)`` of the package it drives."""
