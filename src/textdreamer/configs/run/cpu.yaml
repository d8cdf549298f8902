# make run on 2 CPU cores: the whole pipeline in under 10 minutes (two stages side by side). The
# stage budgets are cut from the cpu presets (lm 1500 steps, brains 1500, policy 800 iterations):
# the report shows the pipeline working end to end, benchmarks/ holds the full-length figures.
jobs: 2
lm_steps: 300
brain_steps: 300
policy_iterations: 250
cache_hops: 0
cache_path_headings: true
