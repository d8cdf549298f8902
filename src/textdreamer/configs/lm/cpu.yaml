# Embedded LM sized for 2 CPU cores: a 2+2-layer T5 of width 128.
vocab_size: 4000
extra_ids: 32
d_model: 128
d_ff: 512
d_kv: 32
num_layers: 2
num_decoder_layers: 2
num_heads: 4
seq_len: 96
steps: 1500
batch_size: 32
lr: 2.0e-3
warmup: 100
eval_every: 250
