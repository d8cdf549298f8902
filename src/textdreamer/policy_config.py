"""Policy model (section ``policy``) and trainer (section ``train``) config.

Presets: ``configs/policy/{tiny,cpu,paper}.yaml`` and ``configs/train/{tiny,cpu,paper}.yaml``. The
``paper`` sizes are DUET's (``run_r2r.sh``: hidden 768, 4 cross-modal layers, 12 heads, 2 panorama
layers, batch 8, lr 1e-5, 200k iterations, ml_weight 0.2, max_action_len 15).
"""

from dataclasses import dataclass, field

from .errors import ConfigError

BRAIN_MODES = ("none", "state", "imagination", "both")
BRAIN_ROWS = ("", "queries")  # policy.brain_rows
SERVE_MODES = ("cache", "recompute", "oracle")
SGCA_VARIANTS = ("left_to_right", "right_to_left", "parallel")
SGCA_FORMS = ("paper", "residual_ln")
# Values of keys added after runs were stored: a stored policy config without the key was trained so.
STORED_LEGACY = {"sgca_form": "residual_ln", "brain_dropout": 0.0}
TEXT_ENCODERS = ("minilm", "lm")
TRAIN_SCHEDULES = ("constant", "cosine")
TRAIN_DEVICES = ("auto", "cpu", "cuda")  # train.distributed.DEVICES (kept free of torch here)


@dataclass
class PolicyConfig:
    hidden_size: int = 256  # width of text, view and node tokens
    num_heads: int = 4  # attention heads of every attention layer
    pano_layers: int = 2  # pre-LN transformer layers of the panorama encoder
    graph_layers: int = 2  # cross-modal graph layers (node->text cross-attention, GASA, FFN)
    ffn_mult: int = 4  # FFN inner width = ffn_mult * hidden_size
    dropout: float = 0.1  # dropout on embeddings, attention outputs and FFNs
    feat_dropout: float = 0.0  # dropout on the raw view features (DUET: 0.4)
    text_encoder: str = "minilm"  # instruction encoder: "minilm" (frozen all-MiniLM-L6-v2 token states) or "lm" (the brains' frozen T5 encoder, as the paper)
    lm: str = ""  # LM checkpoint directory of text_encoder=lm (default: the LM the brains were trained on)
    text_max_len: int = 80  # instruction tokens kept ([CLS]/[SEP] included)
    max_step_embed: int = 100  # size of the step-id embedding table (ids 0..max_step_embed-1)
    gasa: bool = True  # add the partial-graph distance bias w*D + b to the node self-attention logits
    gasa_shared: bool = True  # one scalar (w, b) shared by all heads and layers (DUET); else one per layer and head
    max_steps: int = 15  # decisions per episode; the last one is always STOP (DUET max_action_len)
    brains: str = "none"  # ATD injection (Table 4): none (baseline) | state | imagination | both (SGCA + MCA)
    state_brain: str = ""  # trained state brain directory (brain train --out) for brains=state|both
    imagination_brain: str = ""  # trained imagination brain directory for brains=imagination|both
    brain_cache: str = ""  # HDF5 embedding cache shared by the brains (default: cache.h5 in each brain directory)
    brain_serve: str = "cache"  # brain states from the embedding "cache", "recompute"d every step (NavGPT-2 style), or "oracle": the LM encoding of the true label texts (agents/oracle_source.py)
    sgca_layers: int = 1  # stacked SGCA layers, 1-4 (Table 5; the paper's headline rows use 4)
    sgca_variant: str = "left_to_right"  # SGCA structure (supp. Table 2): left_to_right | right_to_left | parallel
    # residual_ln: softmax(cos / tau), LN(query + A.V) | paper: softmax(cos) A.V (Eq. 6-8). On SYN the paper form
    # carries not even the true label texts (benchmarks/results/syn_brains_scratch_3seeds.json), residual_ln does
    sgca_form: str = "residual_ln"
    sgca_tau: float = 0.1  # initial SGCA temperature (learnable; sgca_form=residual_ln only)
    brain_tokens: int = 0  # 0: every prompt state of a brain enters SGCA/MCA; P > 0: mean-pooled into P segments
    brain_rows: str = ""  # rows of each brain's E_t served: "" every row; "queries" the Q-Former query positions only
    brain_dropout: float = 0.0  # training: share of items per step whose MCA branch (the brains) is left out
    stop_at_best: bool = True  # at episode end move to the visited node with the highest STOP prob (DUET)

    @property
    def cache_pool(self) -> int:
        """P of the brain caches this policy reads (``EmbeddingCache(pool=P)``): ``brain_tokens`` when every
        row is pooled, else 0 (the states unpooled)."""
        return self.brain_tokens if not self.brain_rows else 0

    def validate(self) -> "PolicyConfig":
        """Raise ConfigError (one line naming the key) on an impossible setting; return self."""
        for key, choices in (
            ("brains", BRAIN_MODES),
            ("brain_serve", SERVE_MODES),
            ("sgca_variant", SGCA_VARIANTS),
            ("sgca_form", SGCA_FORMS),
            ("text_encoder", TEXT_ENCODERS),
            ("brain_rows", BRAIN_ROWS),
        ):
            if getattr(self, key) not in choices:
                raise ConfigError(
                    f"config key policy.{key}: expected one of {', '.join(choices)}, got {getattr(self, key)!r}"
                )
        if self.brain_rows and self.brain_serve == "oracle":
            raise ConfigError("config key policy.brain_rows: the oracle serves label texts, not a brain's query rows")
        if not 1 <= self.sgca_layers <= 4:
            raise ConfigError(f"config key policy.sgca_layers: expected 1-4 (Table 5), got {self.sgca_layers}")
        for key, least in (
            ("hidden_size", 1),
            ("num_heads", 1),
            ("pano_layers", 0),
            ("graph_layers", 1),
            ("ffn_mult", 1),
            ("max_steps", 1),
            ("brain_tokens", 0),
            ("text_max_len", 2),
        ):
            if getattr(self, key) < least:
                raise ConfigError(f"config key policy.{key}: must be >= {least}, got {getattr(self, key)}")
        if self.hidden_size % self.num_heads:
            raise ConfigError(
                f"config key policy.num_heads: {self.num_heads} does not divide policy.hidden_size = {self.hidden_size}"
            )
        if not 0 <= self.brain_dropout < 1:
            raise ConfigError(f"config key policy.brain_dropout: expected 0 <= p < 1, got {self.brain_dropout}")
        if self.sgca_tau <= 0:
            raise ConfigError(f"config key policy.sgca_tau: must be > 0, got {self.sgca_tau}")
        return self

    @classmethod
    def from_stored(cls, stored: dict) -> "PolicyConfig":
        """The config a run stored (``meta.json`` / ``run.json``); keys it predates get their old values
        (:data:`STORED_LEGACY`), so e.g. a run without ``sgca_form`` rebuilds the ``residual_ln`` SGCA."""
        return cls(**stored_policy(stored))

    def inert_keys(self) -> tuple[str, ...]:
        """Keys that do not change this config's model (SGCA keys without SGCA, tau of the paper form, the
        brains' keys without brains)."""
        if self.brains == "none":
            return ("sgca_layers", "sgca_form", "sgca_tau", "brain_dropout")
        if self.brains != "both" or self.sgca_variant == "parallel":
            return ("sgca_layers", "sgca_form", "sgca_tau")
        return ("sgca_tau",) if self.sgca_form == "paper" else ()


def stored_policy(stored: dict) -> dict:
    """A stored policy config dict with :data:`STORED_LEGACY` filled in where the key is absent."""
    return {**STORED_LEGACY, **stored}


@dataclass
class TrainConfig:
    seed: int = 0  # seed of torch, numpy and random (initialisation, episode order, sampling, dropout)
    iterations: int = 2000  # optimizer steps; each has one teacher-forced and one sampled rollout
    batch_size: int = 16  # episodes per rollout
    lr: float = 3e-4  # AdamW peak learning rate
    weight_decay: float = 0.01  # AdamW weight decay
    warmup_iters: int = 100  # linear warmup steps of the learning rate
    schedule: str = "constant"  # after warmup: "constant" (DUET) or "cosine" (decay to 10% at the end)
    grad_clip: float = 5.0  # max gradient norm (DUET: 40)
    bc_weight: float = 0.2  # lambda in L = lambda * BC + PID (DUET ml_weight 0.2)
    pid_weight: float = 1.0  # weight of the PID term (1 in the paper; 0 turns it off for ablations)
    injection_lr_scale: float = 1.0  # learning rate of the ATD injection (SGCA, MCA, projections) / train.lr
    bc_warmup_iters: int = 0  # first iterations with the teacher-forced BC rollout alone (no sampled PID rollout)
    val_every: int = 200  # iterations between validations on val_seen and val_unseen (0: only at the end)
    val_splits: list[str] = field(
        default_factory=lambda: ["val_seen", "val_unseen"]
    )  # splits validated during training
    best_split: str = "val_seen"  # the best checkpoint is the one of the highest SPL on this split (one of val_splits; DUET: val_unseen)
    val_max_episodes: int = 0  # episodes per validation split, the first n in file order (0: all)
    eval_batch_size: int = 64  # episodes per greedy validation rollout
    ckpt_every: int = 100  # iterations between resumable checkpoints (also written at the end)
    log_every: int = 10  # iterations between metrics.jsonl / TensorBoard training records
    train_max_episodes: int = 0  # use only the first n training episodes (0: all; for overfitting tests)
    init_from: str = ""  # a policy run (its best checkpoint) or checkpoint to start from: tensors of the same name and shape are copied, the rest (e.g. ATD's injection) keep their initialisation
    threads: int = 0  # torch intra-op threads (0: leave torch's default)
    device: str = (
        "auto"  # "auto" (CUDA when available) | "cpu" | "cuda" (cuda:LOCAL_RANK under torchrun; bf16 autocast)
    )

    def validate(self) -> "TrainConfig":
        """Raise ConfigError (one line naming the key) on an impossible setting; return self.

        Run when the config loads, so that ``textdreamer run`` stops before its first stage (the
        trainer checks again, for configs built in code)."""
        for key in ("iterations", "batch_size", "eval_batch_size", "ckpt_every", "log_every"):
            if getattr(self, key) < 1:
                raise ConfigError(f"config key train.{key}: must be >= 1, got {getattr(self, key)}")
        for key in (
            "warmup_iters",
            "bc_warmup_iters",
            "val_every",
            "val_max_episodes",
            "train_max_episodes",
            "threads",
            "weight_decay",
        ):
            if getattr(self, key) < 0:
                raise ConfigError(f"config key train.{key}: must be >= 0, got {getattr(self, key)}")
        for key in ("lr", "grad_clip", "injection_lr_scale"):
            if not getattr(self, key) > 0:  # (a negative clip norm would flip the gradient)
                raise ConfigError(f"config key train.{key}: must be > 0, got {getattr(self, key)}")
        if self.bc_weight < 0 or self.pid_weight < 0 or self.bc_weight + self.pid_weight == 0:
            raise ConfigError("config keys train.bc_weight / train.pid_weight: need non-negative weights, not both 0")
        if self.schedule not in TRAIN_SCHEDULES:
            raise ConfigError(
                f"config key train.schedule: expected {' or '.join(TRAIN_SCHEDULES)}, got {self.schedule!r}"
            )
        if self.device not in TRAIN_DEVICES:
            raise ConfigError(
                f"config key train.device: expected one of {', '.join(TRAIN_DEVICES)}, got {self.device!r}"
            )
        if not self.val_splits:
            raise ConfigError("config key train.val_splits: at least one split is needed (best checkpoint)")
        if self.val_splits and self.best_split not in self.val_splits:
            raise ConfigError(
                f"config key train.best_split: {self.best_split!r} is not one of train.val_splits "
                f"({', '.join(self.val_splits)})"
            )
        return self
