# DUET sizes (run_r2r.sh): hidden 768, 4 cross-modal layers, 12 heads, 2 panorama layers.
hidden_size: 768
num_heads: 12
pano_layers: 2
graph_layers: 4
ffn_mult: 4
dropout: 0.1
feat_dropout: 0.4
text_max_len: 200
max_steps: 15
