# Tests: every stage in seconds (two jobs side by side, as make run).
jobs: 2
lm_steps: 0
brain_steps: 0
policy_iterations: 0
cache_hops: 1
cache_path_headings: true
