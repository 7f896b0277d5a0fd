"""Recording: highway-env + Stable-Baselines3 rollouts under the SCPS supervisor, logged to MCAP."""
