# `textdreamer run --config cpu` (make run) on 2 CPU cores: the whole pipeline in under 10 minutes, two
# jobs side by side. The baseline trains 200 iterations (100 of BC alone) beside the LM pretraining;
# then, beside each other, baseline and ATD each fine-tune it 50 iterations: the two rows compared. The
# other sections' keys below are the stage budgets the pipeline cuts from the cpu presets (lm 1500 steps,
# brains 1500, policy 800 iterations); benchmarks/ holds the full-length figures. Other commands given
# --config cpu read only the run section of this file.
run:
  jobs: 2
  cache_hops: 0
  cache_path_headings: true
  fine_tune: 50
lm:
  # the LM is the long pole of its stage: about as long as the baseline beside it
  steps: 180
brain:
  steps: 240
train:
  iterations: 200
  val_every: 50
  # BC at full weight beside PID (the cpu preset's 0.2 is DUET's): with 0.2 the first PID iterations of
  # this short budget learn to wander (TL 35-47 m at 150-250, SR below greedy after the fine-tune);
  # benchmarks/results/syn_bc_weight.json: val_seen SPL 33.3 / 31.5 at 200 / 250 vs 11.2 / 26.6
  bc_weight: 1.0
