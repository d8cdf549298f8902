# Tests: every stage in seconds (two jobs side by side, and the fine-tune rows, as make run).
run:
  jobs: 2
  cache_hops: 1
  cache_path_headings: true
  fine_tune: 4
