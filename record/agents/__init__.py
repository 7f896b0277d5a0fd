"""Agents: SB3 policies loaded without unpickling, user functions, and training the base DQN."""
