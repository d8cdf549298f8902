# make run on 2 CPU cores: the whole pipeline in under 10 minutes (two stages side by side). The
# stage budgets are cut from the cpu presets (lm 1500 steps, brains 1500, policy 800 iterations):
# 300 policy iterations (100 of BC alone) with a validation every 50; benchmarks/ holds the
# full-length figures (800 iterations).
jobs: 2
lm_steps: 300
brain_steps: 300
policy_iterations: 300
policy_val_points: 6
cache_hops: 0
cache_path_headings: true
