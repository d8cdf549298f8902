# Brains sized for 2 CPU cores: a 2-layer Q-Former of width 128 with 8 queries.
num_query_tokens: 8
qformer_hidden: 128
qformer_layers: 2
qformer_heads: 4
qformer_intermediate: 256
encoder_hidden: 128
max_instruction_tokens: 80
max_prompt_tokens: 112
max_target_tokens: 64
lr: 3.0e-4
weight_decay: 0.05
batch_size: 16
steps: 1500
warmup: 50
eval_every: 250
max_val_records: 256
