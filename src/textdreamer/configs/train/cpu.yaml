# 2 CPU cores: ~10 minutes of training on SYN cpu (one thread, ~0.65 s per iteration of 16 episodes).
iterations: 800
batch_size: 16
lr: 0.0003
weight_decay: 0.01
warmup_iters: 100
schedule: cosine
grad_clip: 5.0
bc_weight: 0.2
# behaviour cloning alone for the first 100 iterations (~1 SYN epoch), then BC + PID
bc_warmup_iters: 100
val_every: 200
eval_batch_size: 64
ckpt_every: 200
log_every: 25
threads: 1
device: cpu
