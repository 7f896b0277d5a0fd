"""Simulation: the paper's environments, highway-env's speed-ups and the batch simulator, scenes."""
