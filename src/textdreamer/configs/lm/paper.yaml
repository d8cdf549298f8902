# The paper uses a real Flan-T5-XL (pass its directory as --lm); this is the largest embedded
# alternative: a T5-small-sized model (6+6 layers, width 512) for a GPU.
vocab_size: 16000
extra_ids: 100
d_model: 512
d_ff: 1024
d_kv: 64
num_layers: 6
num_decoder_layers: 6
num_heads: 8
seq_len: 128
steps: 20000
batch_size: 128
lr: 1.0e-3
warmup: 1000
eval_every: 1000
