# make run on 2 CPU cores: the whole pipeline in under 10 minutes (two stages side by side).
jobs: 2
lm_steps: 400
brain_steps: 300
policy_iterations: 300
cache_hops: 0
cache_path_headings: true
