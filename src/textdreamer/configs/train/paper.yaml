# DUET fine-tuning schedule (run_r2r.sh): batch 8, lr 1e-5, 200k iterations, ml_weight 0.2.
iterations: 200000
batch_size: 8
lr: 0.00001
weight_decay: 0.01
warmup_iters: 0
schedule: constant
grad_clip: 40.0
bc_weight: 0.2
val_every: 2000
eval_batch_size: 64
ckpt_every: 1000
log_every: 100
