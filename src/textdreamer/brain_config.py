"""Embedded LM pretraining (section ``lm``) and brain training (section ``brain``) config."""

from dataclasses import dataclass

# The tokenizer model brains.tokenizer.train_tokenizer trains for the embedded T5. make run's LM stage
# inputs carry it, so an LM trained by code with another (Unigram, before) is retrained, not reused.
TOKENIZER_MODEL = "bpe"


@dataclass
class LMConfig:
    encoder: str = "t5"  # "t5": the whole embedded T5 is trained; "minilm": the packaged pretrained MiniLM-L6
    # is the frozen encoder (its WordPiece tokenizer, width 384; vocab_size, d_model, num_layers ignored) and only
    # a T5 decoder (num_decoder_layers, num_heads, d_kv, d_ff) is trained on it (brains/minilm_lm.py)
    vocab_size: int = 4000  # tokenizer vocabulary, sentinels and <pad>/</s>/<unk> included
    extra_ids: int = 32  # T5 sentinel tokens <extra_id_0>... for span corruption
    d_model: int = 128  # T5 width
    d_ff: int = 512  # T5 feed-forward width
    d_kv: int = 32  # T5 per-head key/value width
    num_layers: int = 2  # T5 encoder layers
    num_decoder_layers: int = 2  # T5 decoder layers
    num_heads: int = 4  # T5 attention heads
    dropout: float = 0.1  # T5 dropout rate during pretraining
    seq_len: int = 96  # packed pretraining sequence length before corruption (tokens)
    noise_density: float = 0.15  # fraction of tokens masked by span corruption
    mean_span: float = 3.0  # mean length of a masked span
    full_target_frac: float = (
        0.5  # share of training sequences whose target is the uncorrupted text (denoising reconstruction)
    )
    full_target_len: int = 48  # tokens of the uncorrupted text in such a target (the decoder's cost grows with it)
    heldout_frac: float = 0.05  # slice of the train text kept out of training for the held-out loss
    steps: int = 1500  # optimizer steps
    batch_size: int = 32  # sequences per step
    lr: float = 2e-3  # AdamW peak learning rate (linear warmup, cosine decay)
    warmup: int = 100  # warmup steps
    weight_decay: float = 0.01  # AdamW weight decay
    eval_every: int = 250  # steps between held-out evaluations
    seed: int = 0  # seed of the text split, corruption and initialisation
    # the brains' prompts and the train split's label texts (labels/{state,imagination}_train.jsonl: collect
    # them first) join the corpus, so the frozen decoder can write the answers' template words ("done:",
    # "now:", "next landmark:", "left: ...") that the world's text never has (without them it spells
    # them letter by letter and the brains write caption-like text whatever the label)
    corpus_labels: bool = True


@dataclass
class BrainConfig:
    num_query_tokens: int = 8  # learnable Q-Former queries (n); an InstructBLIP checkpoint brings its own
    qformer_hidden: int = 128  # Q-Former width d1 (ignored when starting from InstructBLIP weights)
    qformer_layers: int = 2  # Q-Former layers
    qformer_heads: int = 4  # Q-Former attention heads
    qformer_intermediate: int = 256  # Q-Former feed-forward width
    cross_attention_frequency: int = 1  # a cross-attention to the views every k Q-Former layers
    encoder_hidden: int = 128  # width the view tokens (feature + angle) are projected to (Q-Former encoder_hidden_size)
    qformer_dropout: float = 0.1  # Q-Former hidden and attention dropout
    max_instruction_tokens: int = 80  # instruction tokens given to the Q-Former and to the LM prompt
    max_prompt_tokens: int = 112  # LM prompt tokens (system prompt + instruction + candidates)
    max_target_tokens: int = 64  # target text tokens (longer labels are cut)
    zero_visual: bool = False  # ablation: zero the Q-Former's visual input (the blind baseline)
    candidate_views: bool = False  # add a learned embedding of its direction word to the view toward each candidate
    # the views as text: the prompt lists each candidate with the BLIP caption of the view toward it ("left (a
    # kitchen with a stove)"; the state brain as "Around: ..."), which a pretrained LM reads; the blind twin
    # (zero_visual) keeps the plain prompt. Needs the root's captions files
    view_captions: bool = False
    visual_gate: bool = (
        False  # scale the view tokens by tanh(g), g learnable from 0: the brain starts as its blind twin
    )
    # a causal LM reads [<bos>; system prompt + instruction; queries; the rest]: the frozen LM's states of
    # that prefix need no gradient and are computed once per instruction of a batch (False: queries first)
    prompt_first: bool = False
    # training batches of runs of this many records of one instruction (an epoch still sees each record once;
    # 0: records drawn one by one): with prompt_first their prefix is computed once per run
    records_per_instruction: int = 0
    # BLIP-2's first stage before the LM steps (brains/align.py): InfoNCE of the projected queries' mean
    # against the frozen LM's embedding of the target words, batches of runs of one instruction; no LM pass
    # (the align_* keys are off at their defaults, so runs written before they existed still resume)
    align_steps: int = 0
    align_batch_size: int = 0  # records per alignment step (0: 64)
    align_records_per_instruction: int = 0  # runs of one instruction's records, its other poses the negatives (0: 8)
    align_through_projection: bool = False  # align W_p itself instead of a head of the stage alone (BLIP-2's)
    # the LM stage trains W_p (language_projection) alone: the aligned queries, Q-Former and view projection stay
    # as the alignment left them, LLaVA's first stage (needs align_steps; False: everything trains on)
    freeze_aligned: bool = False
    # each projected query row rescaled to the frozen LM's mean token-embedding norm: the queries enter the
    # LM's residual stream at a token's scale (SmolLM2: projected queries ~25-31, its token embeddings 3.2)
    query_norm: bool = False
    # the last k projected queries read as the frozen LM's next-token distribution (their logits against the input
    # embedding table, a tied LM head's) and entered as the expected token embedding, softmax(q E^T) E: soft words,
    # mixtures of the LM's own token embeddings, which a pretrained LM copies from its context; the other queries
    # stay free soft-prompt vectors (0: none; k = num_query_tokens: all; the instance's n caps k)
    soft_words: int = 0
    # the alignment (brain.align_steps) trains the soft words themselves instead of the InfoNCE: the cross-entropy
    # of the soft words' mixed token distribution, mean_n softmax(W_p Q'_n E^T), on each distinct token of the
    # record's target, so the soft words become the answer's words before the LM stage (needs soft_words)
    align_words: bool = False
    # with align_words, the words of this field of the target alone ("now": the state's current sub-instruction,
    # whose words tell the poses apart where the whole state target's bag does not; "": the whole target)
    align_words_field: str = ""
    # the LM stage's sequence-level InfoNCE (brains/align.py pose_rank_loss), weighted: each record's target
    # against the other targets of its instruction's records in the batch, by their LM likelihoods (needs
    # records_per_instruction >= 2); the validation then also ranks each record's instruction texts (0: off)
    rank_weight: float = 0.0
    lr: float = 3e-4  # AdamW learning rate (paper: 1e-5)
    weight_decay: float = 0.05  # AdamW weight decay (paper: 0.05)
    batch_size: int = 16  # records per step (paper: 1)
    steps: int = 1500  # optimizer steps
    warmup: int = 50  # linear warmup steps
    grad_clip: float = 1.0  # gradient norm clip
    eval_every: int = 250  # steps between validation and checkpoint
    val_split: str = "val_seen"  # labels split of the validation picking the best checkpoint (not val_unseen)
    max_val_records: int = 256  # validation records (a fixed, seeded sample)
    max_train_records: int = 0  # cap on training records (0: all)
    max_new_tokens: int = 0  # generation length for explain and text metrics (0: max_target_tokens, the labels' length)
    seed: int = 0  # seed of initialisation, sampling order and validation subset
