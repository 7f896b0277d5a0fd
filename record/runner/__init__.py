"""Running: configurations, rollouts, the grid, local / pool / Ray execution, the user-loop API."""
