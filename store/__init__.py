"""The shared reference store: clean runs recorded to MCAP, keyframes indexed by pose, queried over Zenoh."""
