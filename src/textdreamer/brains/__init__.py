"""The two brains: Q-Former + frozen T5 for state estimation (left) and imagination (right)."""
