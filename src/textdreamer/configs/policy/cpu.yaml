# 2 CPU cores, ~15 minutes of training on SYN.
hidden_size: 128
num_heads: 4
pano_layers: 2
graph_layers: 2
ffn_mult: 2
dropout: 0.1
feat_dropout: 0.1
max_steps: 15
