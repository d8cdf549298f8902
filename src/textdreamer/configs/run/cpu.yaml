# `textdreamer run --config cpu` (make run) on 2 CPU cores: the whole pipeline in under 10 minutes (two
# stages side by side). The other sections' keys below are the stage budgets the pipeline cuts from the
# cpu presets (lm 1500 steps, brains 1500, policy 800 iterations): 300 policy iterations (100 of BC
# alone) with a validation every 50; benchmarks/ holds the full-length figures (800 iterations). Other
# commands given --config cpu read only the run section of this file.
run:
  jobs: 2
  cache_hops: 0
  cache_path_headings: true
lm:
  steps: 300
brain:
  steps: 300
train:
  iterations: 300
  val_every: 50
