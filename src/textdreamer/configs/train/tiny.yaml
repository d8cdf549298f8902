# Unit tests: trains a few iterations in seconds.
iterations: 20
batch_size: 4
lr: 0.001
warmup_iters: 0
grad_clip: 5.0
val_every: 0
eval_batch_size: 16
ckpt_every: 10
log_every: 5
threads: 1
device: cpu
