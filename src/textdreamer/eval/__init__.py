"""Reference metrics (TL NE SR OSR SPL nDTW sDTW CLS), scoring and leaderboard files."""
