# Brains for tests: a 1-layer Q-Former of width 32 with 4 queries, a few steps.
num_query_tokens: 4
qformer_hidden: 32
qformer_layers: 1
qformer_heads: 2
qformer_intermediate: 64
encoder_hidden: 32
qformer_dropout: 0.0
max_instruction_tokens: 48
max_prompt_tokens: 96
max_target_tokens: 48
lr: 3.0e-3
batch_size: 8
steps: 20
warmup: 2
eval_every: 10
max_val_records: 32
