# 2 CPU cores, ~15 minutes of training on SYN.
hidden_size: 128
num_heads: 4
pano_layers: 2
graph_layers: 2
ffn_mult: 2
# no dropout: on CPU its masks cost ~20% of a training step (bench_step), and SYN learns without it
dropout: 0.0
feat_dropout: 0.0
# each brain's states mean-pooled to 16 tokens before SGCA/MCA (the injection's cost scales with them)
brain_tokens: 16
max_steps: 15
