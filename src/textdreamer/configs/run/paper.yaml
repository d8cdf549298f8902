# Paper sizes: every stage runs its preset's full length.
jobs: 1
lm_steps: 0
brain_steps: 0
policy_iterations: 0
cache_hops: 2
