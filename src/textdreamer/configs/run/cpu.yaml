# `textdreamer run --config cpu` (make run) on 2 CPU cores: the whole pipeline in about 10 minutes, two
# jobs side by side. The baseline trains 250 iterations (100 of BC alone) beside the LM pretraining;
# then, beside each other, baseline and ATD each fine-tune it 100 iterations: the two rows compared. The
# other sections' keys below are the stage budgets the pipeline cuts from the cpu presets (lm 1500 steps,
# brains 1500, policy 800 iterations); benchmarks/ holds the full-length figures. Other commands given
# --config cpu read only the run section of this file.
run:
  jobs: 2
  cache_hops: 0
  cache_path_headings: true
  fine_tune: 100
lm:
  steps: 300
brain:
  steps: 300
train:
  iterations: 250
  val_every: 50
