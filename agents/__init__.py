"""Robot-side code: the agent that publishes a robot's frames and poses, and the simulated site."""
