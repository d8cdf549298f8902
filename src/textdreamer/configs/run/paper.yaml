# Paper sizes: every stage runs its preset's full length.
run:
  jobs: 1
  cache_hops: 2
