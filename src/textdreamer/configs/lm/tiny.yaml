# Embedded LM for tests: a 2+2-layer T5 of width 32, a few steps.
vocab_size: 200
extra_ids: 16
d_model: 32
d_ff: 64
d_kv: 16
num_layers: 2
num_decoder_layers: 2
num_heads: 2
seq_len: 48
steps: 30
batch_size: 8
lr: 3.0e-3
warmup: 5
eval_every: 15
