# Unit tests: a few seconds on CPU.
hidden_size: 32
num_heads: 2
pano_layers: 1
graph_layers: 1
ffn_mult: 2
dropout: 0.0
feat_dropout: 0.0
max_steps: 8
