# Paper settings (Sec. 4.2): InstructBLIP-Flan-T5-XL Q-Former (12 layers, width 768, 32 queries come
# with the checkpoint), AdamW lr 1e-5, weight decay 0.05, batch size 1.
num_query_tokens: 32
qformer_hidden: 768
qformer_layers: 12
qformer_heads: 12
qformer_intermediate: 3072
cross_attention_frequency: 2
encoder_hidden: 1408
max_instruction_tokens: 128
max_prompt_tokens: 256
max_target_tokens: 128
lr: 1.0e-5
weight_decay: 0.05
batch_size: 1
steps: 200000
warmup: 1000
eval_every: 5000
max_val_records: 2000
