"""The two brains (paper Sec. 3.1, Eqs. 1-4): a Q-Former over the panorama + a frozen LM (T5 or a causal LLM).

Both brains are one :class:`Brain`; :class:`StateEstimationBrain` (left) and :class:`ImaginationBrain`
(right) differ only in their prompt. Per sample (InstructBLIP style, joined by hand):

    view tokens   V = LayerNorm(W_v [f_i ; a_i])                 [B, 36, E]   f_i: view feature [D], a_i: angle [4]
                  (``brain.visual_gate``: V = tanh(g) V, one learnable scalar g = 0 at the start, Flamingo style)
    queries       Q' = QFormer(Q, instruction tokens, cross-attn V)[:, :n]   [B, n, d1]      (Eq. 1 / 3)
    LM input      X = [W_p Q' ; Embed(prompt tokens)]               [B, n + L, d_lm]
                  (``brain.soft_words=k``: its last k rows softmax(W_p Q' E^T) E, E the LM's input embeddings [V, d_lm])
    text          R_t / I_t = T5(X) (generate), loss = CE(T5(X), target)  (Eqs. 2, 4, 5)
                  (``brain.view_captions``: the prompt lists each candidate with the caption of the view toward
                  it, "left (a kitchen with a stove)": the views as text, which a pretrained LM reads; the state
                  brain's prompt gets them as "Around: ..."; its blind twin, ``zero_visual``, keeps the plain prompt)
    State E_t / Imagine E_t = T5.encoder(X)                         [B, n + L, d_lm]

A decoder-only LM (InstructBLIP-Vicuna's layout: SmolLM2, Gemma, LLaMA) reads the same input as one causal
sequence, ``[<bos> ; W_p Q' ; prompt ; "\n" ; target </s>]``: the loss is the cross-entropy of the target
tokens only (logits computed at those positions alone), State / Imagine E_t are the LM's last hidden states
over queries + prompt (``<bos>`` left out) [B, n + L, d_lm], and ``generate`` continues the prompt.
With ``brain.prompt_first`` the sequence is ``[<bos> ; system prompt + instruction ; W_p Q' ; candidates +
task ; "\n" ; target </s>]``: nothing trained comes before the queries, so the LM's states of that prefix
are computed without gradient, once per distinct instruction of a batch (a rollout's or a cache fill's
batch holds a few instructions at many poses), and reused as a KV cache; E_t rows stay in the order
queries, prompt tokens (the prefix's, then the rest's).

Only the query tokens Q, the Q-Former, ``language_projection`` (W_p) and the view-input projection
W_v (which maps the features to the Q-Former's ``encoder_hidden_size``) have gradients; the LM stays
frozen in eval mode. With an InstructBLIP backbone, Q, the Q-Former and W_p start from its weights.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import nn
from transformers import DynamicCache, InstructBlipQFormerConfig, InstructBlipQFormerModel

from ..brain_config import BrainConfig
from ..errors import ConfigError
from .backbone import Backbone, freeze, is_decoder_only, lm_states, lm_width
from .directions import DIRECTIONS

BRAIN_KINDS = ("state", "imagination")


@dataclass
class BrainInput:
    """One batch of brain inputs.

    Attributes:
        instructions: B instruction strings.
        views: [B, 36, D] float view features of the current panorama.
        angles: [B, 36, 4] angle features of the views relative to the agent's heading.
        candidates: per sample, the direction words of the candidate neighbours (imagination prompt).
        targets: B target strings (training and validation only).
        view_dirs: [B, 36] long: 1 + the ``DIRECTIONS`` index of the candidate a view points at, 0 for
            the other views (``brain.candidate_views``).
        candidate_captions: per sample, the caption of the view toward each candidate, in ``candidates``
            order (``brain.view_captions``; ``inputs.Observer(view_captions=True)`` fills it).
    """

    instructions: list[str]
    views: torch.Tensor
    angles: torch.Tensor
    candidates: list[list[str]] | None = None
    targets: list[str] | None = None
    view_dirs: torch.Tensor | None = None
    candidate_captions: list[list[str]] | None = None

    def __len__(self) -> int:
        return len(self.instructions)


MEMO_SIZE = 100_000  # token id lists a brain keeps (per prompt text and budget)


class PromptToken(NamedTuple):
    """One LM prompt token: its text; part 0 the system prompt, 1 the instruction, 2 the rest (candidates,
    task), 3 ``</s>``; its characters [start, end) in that part; the index of the candidate whose direction
    word it spells in the ``Candidates:`` list (-1: none)."""

    text: str
    part: int
    start: int
    end: int
    candidate: int


class Brain(nn.Module):
    """Q-Former + frozen T5. ``kind`` picks the prompt; subclasses name the paper's two brains."""

    kind = "brain"
    system_prompt = ""
    task_prompt = ""

    def __init__(self, backbone: Backbone, cfg: BrainConfig, feature_dim: int):
        super().__init__()
        self.cfg, self.feature_dim = cfg, feature_dim
        self.digest: str | None = None  # set by brains.trained.load_brain: keys the embedding cache
        self.tokenizer, self.qformer_tokenizer = backbone.tokenizer, backbone.qformer_tokenizer
        self.lm = freeze(backbone.lm)
        self.decoder_only = is_decoder_only(self.lm)
        tok = self.tokenizer
        # after the prompt: </s> closes T5's encoder input; a causal LM's answer starts on a new line
        self._prompt_end = tok("\n", add_special_tokens=False)["input_ids"] if self.decoder_only else [tok.eos_token_id]
        self._bos = [tok.bos_token_id] if self.decoder_only and tok.bos_token_id is not None else []
        self.prompt_first = cfg.prompt_first and self.decoder_only
        init = backbone.qformer_init
        if init is not None:
            qcfg = InstructBlipQFormerConfig(
                **{
                    **init.config.to_dict(),
                    "max_position_embeddings": max(init.config.max_position_embeddings, cfg.max_instruction_tokens),
                }
            )
            n = init.query_tokens.shape[1]
        else:
            qcfg = InstructBlipQFormerConfig(
                vocab_size=len(self.qformer_tokenizer),
                hidden_size=cfg.qformer_hidden,
                num_hidden_layers=cfg.qformer_layers,
                num_attention_heads=cfg.qformer_heads,
                intermediate_size=cfg.qformer_intermediate,
                cross_attention_frequency=cfg.cross_attention_frequency,
                encoder_hidden_size=cfg.encoder_hidden,
                max_position_embeddings=cfg.max_instruction_tokens,
                hidden_dropout_prob=cfg.qformer_dropout,
                attention_probs_dropout_prob=cfg.qformer_dropout,
                pad_token_id=self.qformer_tokenizer.pad_token_id,
            )
            n = cfg.num_query_tokens
        self.num_queries = n
        self.num_soft_words = min(int(cfg.soft_words), n)  # brain.soft_words: the last k queries
        limit = getattr(self.lm, "max_input_tokens", None)  # absolute positions (the MiniLM encoder): a cap
        if limit is not None and n + cfg.max_prompt_tokens > limit:
            raise ConfigError(
                f"brain: {n} queries + brain.max_prompt_tokens {cfg.max_prompt_tokens} exceed the LM encoder's "
                f"{limit} positions"
            )
        self.view_proj = nn.Linear(feature_dim + 4, qcfg.encoder_hidden_size)
        self.view_norm = nn.LayerNorm(qcfg.encoder_hidden_size)
        # candidate marker (like the policy's nav-type embedding): which view looks at which candidate
        self.view_dir_embed = (
            nn.Embedding(len(DIRECTIONS) + 1, qcfg.encoder_hidden_size) if cfg.candidate_views else None
        )
        # gate on the view tokens (brain.visual_gate): tanh(0) = 0, so training starts from the blind twin
        self.visual_gate = nn.Parameter(torch.zeros(())) if cfg.visual_gate else None
        self.query_tokens = nn.Parameter(torch.randn(1, n, qcfg.hidden_size) * qcfg.initializer_range)
        self.qformer = InstructBlipQFormerModel(qcfg)
        self.language_projection = nn.Linear(qcfg.hidden_size, lm_width(self.lm))
        # brain.query_norm: the LM's mean token-embedding norm (a constant of the frozen LM, not saved)
        token_norm = self.lm.get_input_embeddings().weight.detach().norm(dim=-1).mean() if cfg.query_norm else None
        self.register_buffer("token_norm", token_norm, persistent=False)
        if init is not None:
            self._load_init(init, qcfg)

    def _load_init(self, init, qcfg) -> None:
        sd = dict(init.qformer)
        key = "embeddings.word_embeddings.weight"
        vocab = len(self.qformer_tokenizer)
        if key in sd and sd[key].shape[0] != vocab:  # a tokenizer other than the checkpoint's: resize the rows
            new = self.qformer.get_input_embeddings().weight.detach().clone()
            k = min(vocab, sd[key].shape[0])
            if new.shape[0] != vocab:
                self.qformer.set_input_embeddings(nn.Embedding(vocab, qcfg.hidden_size, padding_idx=qcfg.pad_token_id))
                new = self.qformer.get_input_embeddings().weight.detach().clone()
            new[:k] = sd[key][:k]
            sd[key] = new
        pos = "embeddings.position_embeddings.weight"
        if pos in sd and sd[pos].shape[0] < qcfg.max_position_embeddings:
            grown = self.qformer.embeddings.position_embeddings.weight.detach().clone()
            grown[: sd[pos].shape[0]] = sd[pos]
            sd[pos] = grown
        self.qformer.load_state_dict(sd, strict=False)
        with torch.no_grad():
            self.query_tokens.copy_(init.query_tokens)
        self.language_projection.load_state_dict(init.language_projection)

    # ---- modes and trainable state ------------------------------------------------------------------
    def train(self, mode: bool = True):
        super().train(mode)
        self.lm.eval()  # the LM is frozen in both stages: never in train mode
        return self

    def freeze_all_but_projection(self) -> None:
        """``brain.freeze_aligned``: stop the gradients of every trained weight but W_p (language_projection)."""
        for name, p in self.named_parameters():
            if not name.startswith(("lm.", "language_projection.")):
                p.requires_grad_(False)

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """Only the trained weights (queries, Q-Former, projections): what a checkpoint stores."""
        return {k: v for k, v in self.state_dict().items() if not k.startswith("lm.")}

    def load_trainable_state_dict(self, sd: dict[str, torch.Tensor]) -> None:
        missing, unexpected = self.load_state_dict(sd, strict=False)
        missing = [k for k in missing if not k.startswith("lm.")]
        if missing or unexpected:
            raise ValueError(f"brain weights do not match: missing {missing[:3]}, unexpected {unexpected[:3]}")

    @property
    def device(self) -> torch.device:
        return self.query_tokens.device

    # ---- text ---------------------------------------------------------------------------------------
    @property
    def reads_captions(self) -> bool:
        """``brain.view_captions`` on a sighted brain: its prompt names what each candidate's view shows."""
        return self.cfg.view_captions and not self.cfg.zero_visual

    def prompt_candidates(self, inp: BrainInput) -> list[list[str]] | None:
        """Per sample the candidates as the prompt lists them: the direction words, or with
        :attr:`reads_captions` each followed by its view's caption ("left (a kitchen with a stove)")."""
        if not self.reads_captions or inp.candidates is None:
            return inp.candidates
        if inp.candidate_captions is None:
            raise ValueError("brain.view_captions needs BrainInput.candidate_captions (inputs.Observer.for_brain)")
        return [
            [f"{w} ({c})" for w, c in zip(words, caps, strict=True)]
            for words, caps in zip(inp.candidates, inp.candidate_captions, strict=True)
        ]

    def prompt_parts(self, instruction: str, candidates: list[str] | None) -> tuple[str, str, str]:
        """(prefix, instruction, suffix) of the LM prompt; only the instruction part is truncated."""
        return f"{self.system_prompt} Instruction:", instruction, self.task_prompt

    def _prompt_row(self, instruction: str, candidates: list[str] | None, spans: bool = False, split: bool = False):
        """Token ids of one prompt; with ``spans`` also, per token, its (part 0-2, start, end) characters in
        :meth:`prompt_parts` (the closing ``</s>``, or a causal LM's newline: part 3).

        Over ``brain.max_prompt_tokens`` the system prompt gives way first (its start is cut, so its
        closing "Instruction:" stays): the instruction (at most ``brain.max_instruction_tokens``) and
        the candidates always reach the LM; only when they alone are too long is the end cut."""
        tok, cfg = self.tokenizer, self.cfg
        parts = self.prompt_parts(instruction, candidates)
        if spans:
            enc = tok(list(parts), add_special_tokens=False, return_offsets_mapping=True)
        else:  # each part once: the system prompt is shared, an instruction and a candidate list recur
            enc = {
                "input_ids": [
                    self._memo(("part", text), lambda t=text: tok(t, add_special_tokens=False)["input_ids"])
                    for text in parts
                ]
            }
        end = self._prompt_end
        budget = cfg.max_prompt_tokens - len(end)
        n_instr = min(len(enc["input_ids"][1]), cfg.max_instruction_tokens)
        room = max(0, budget - n_instr - len(enc["input_ids"][2]))
        keep = (slice(max(0, len(enc["input_ids"][0]) - room), None), slice(0, n_instr), slice(None))
        ids = [i for k in range(3) for i in enc["input_ids"][k][keep[k]]][:budget]
        ids.extend(end)
        if split:  # (prefix: system prompt + instruction; the rest: candidates, task, end)
            n = min(len(enc["input_ids"][0][keep[0]]) + n_instr, len(ids) - len(end))
            return tuple(ids[:n]), ids[n:]
        if not spans:
            return ids
        where = [(k, *se) for k in range(3) for se in enc["offset_mapping"][k][keep[k]]][: len(ids) - len(end)]
        return ids, [*where, *[(3, 0, 0)] * len(end)]

    def _memo(self, key: tuple, make):
        """``make()`` once per key (token ids depend only on the text and the token budgets): a rollout
        asks for the same instruction's prompt at every step. At most MEMO_SIZE entries are kept."""
        memo = self.__dict__.setdefault("_token_memo", {})
        if key not in memo:
            if len(memo) >= MEMO_SIZE:
                memo.clear()
            memo[key] = make()
        return memo[key]

    def _prompt_ids(self, inp: BrainInput) -> tuple[torch.Tensor, torch.Tensor]:
        cands = self.prompt_candidates(inp) or [None] * len(inp)
        budget = (self.cfg.max_prompt_tokens, self.cfg.max_instruction_tokens)
        rows = [
            self._memo(("lm", instr, c and tuple(c), budget), lambda i=instr, c=c: self._prompt_row(i, c))
            for instr, c in zip(inp.instructions, cands)
        ]
        return _pad(rows, self.tokenizer.pad_token_id, self.device)

    def _split_rows(self, inp: BrainInput) -> list[tuple[tuple[int, ...], list[int]]]:
        """Per record (prefix ids, the rest's ids) of its prompt (``brain.prompt_first``)."""
        cands = self.prompt_candidates(inp) or [None] * len(inp)
        budget = (self.cfg.max_prompt_tokens, self.cfg.max_instruction_tokens)
        return [
            self._memo(("split", i, c and tuple(c), budget), lambda i=i, c=c: self._prompt_row(i, c, split=True))
            for i, c in zip(inp.instructions, cands)
        ]

    def prompt_tokens(self, instruction: str, candidates: list[str] | None) -> list[PromptToken]:
        """The prompt's tokens as the LM encoder sees them (after the queries), with where each comes from
        (a part missing was cut at ``brain.max_prompt_tokens``); ``candidates`` as :meth:`prompt_candidates`
        gives them (a captioned candidate's tokens all belong to it)."""
        ids, where = self._prompt_row(instruction, candidates, spans=True)
        post = self.prompt_parts(instruction, candidates)[2]
        at = max(post.find("Candidates:"), post.find("Around:"))
        spans = []
        for word in candidates if candidates and at >= 0 else []:
            at = post.find(word, at)
            spans.append((at, at + len(word)))
            at += len(word)
        tokens = self.tokenizer.convert_ids_to_tokens(ids)
        return [
            PromptToken(t, part, s, e, next((c for c, (a, b) in enumerate(spans) if part == 2 and s < b and e > a), -1))
            for t, (part, s, e) in zip(tokens, where)
        ]

    def _qformer_ids(self, inp: BrainInput) -> tuple[torch.Tensor, torch.Tensor]:
        qt, n = self.qformer_tokenizer, self.cfg.max_instruction_tokens
        rows = [self._memo(("qformer", i, n), lambda i=i: qt(i)["input_ids"][:n]) for i in inp.instructions]
        return _pad(rows, qt.pad_token_id, self.device)

    def _target_rows(self, targets: list[str]) -> list[list[int]]:
        """Per target its ids (at most ``max_target_tokens``) ending in </s> (the LM's eos)."""
        tok = self.tokenizer
        return [
            ids[: self.cfg.max_target_tokens - 1] + [tok.eos_token_id]
            for ids in tok(list(targets), add_special_tokens=False)["input_ids"]
        ]

    def _target_ids(self, targets: list[str]) -> torch.Tensor:
        """[B, T] target ids ending in </s>, padded with -100."""
        ids, mask = _pad(self._target_rows(targets), self.tokenizer.pad_token_id, self.device)
        return ids.masked_fill(mask == 0, -100)

    # ---- model --------------------------------------------------------------------------------------
    def queries(self, inp: BrainInput) -> torch.Tensor:
        """Q-Former query outputs projected to the LM width: [B, n, d_lm] (Eqs. 1, 3)."""
        q = self.language_projection(self.qformer_queries(inp))
        if self.num_soft_words:  # brain.soft_words: the last k rows softmax(q E^T) E, mixtures of token embeddings
            k = self.num_soft_words
            q = torch.cat([q[:, :-k], self.soft_words(q[:, -k:])], 1)
        if self.token_norm is not None:  # brain.query_norm: each row at the LM's token-embedding norm
            q = q * (self.token_norm / q.norm(dim=-1, keepdim=True).clamp_min(1e-6))
        return q

    def soft_words(self, q: torch.Tensor) -> torch.Tensor:
        """[B, n, d_lm] -> [B, n, d_lm]: each row as the LM reads it, softmax(q E^T) E over the frozen input
        embedding table E [V, d_lm] (times the LM's embedding scale, Gemma's sqrt(d_lm), so a one-hot row is
        exactly a token's input embedding)."""
        table = self.word_table()
        return torch.softmax(q @ table.T, dim=-1) @ table

    def word_table(self) -> torch.Tensor:
        """[V, d_lm] the frozen LM's input embeddings as its inputs see them (times Gemma's embedding scale)."""
        emb = self.lm.get_input_embeddings()
        scale = getattr(emb, "embed_scale", None)  # absent (LLaMA, SmolLM2): the table itself, no [V, d_lm] copy
        return emb.weight.detach() if scale is None else emb.weight.detach() * scale

    def qformer_queries(self, inp: BrainInput) -> torch.Tensor:
        """The Q-Former's query outputs before W_p: [B, n, d1]."""
        vis = torch.cat([inp.views, inp.angles], -1).to(self.device, torch.float32)  # [B, 36, D + 4]
        if self.cfg.zero_visual:  # the blind twin: no view tokens at all (features, angles, markers)
            enc = self.view_proj(torch.zeros_like(vis))  # [B, 36, E]
        else:
            enc = self.view_proj(vis)
            if self.view_dir_embed is not None:
                if inp.view_dirs is None:
                    raise ValueError("brain.candidate_views needs BrainInput.view_dirs (inputs.Observer.batch)")
                enc = enc + self.view_dir_embed(inp.view_dirs.to(self.device))
        enc = self.view_norm(enc)
        if self.visual_gate is not None:
            enc = torch.tanh(self.visual_gate) * enc
        q_ids, q_mask = self._qformer_ids(inp)
        b = len(inp)
        query = self.query_tokens.expand(b, -1, -1)
        attn = torch.cat([torch.ones(b, self.num_queries, dtype=q_mask.dtype, device=self.device), q_mask], 1)
        out = self.qformer(
            input_ids=q_ids,
            attention_mask=attn,
            query_embeds=query,
            encoder_hidden_states=enc,
            encoder_attention_mask=torch.ones(enc.shape[:2], dtype=torch.long, device=self.device),
        )
        return out.last_hidden_state[:, : self.num_queries]

    def lm_inputs(self, inp: BrainInput) -> tuple[torch.Tensor, torch.Tensor]:
        """LM input ``[<bos> ; projected queries ; prompt embeddings]`` (``<bos>``: a causal LM's, when its
        tokenizer has one), right-padded: embeds [B, b + n + L, d_lm], mask [B, b + n + L]."""
        q = self.queries(inp)
        embed = self.lm.get_input_embeddings()
        if self.prompt_first:  # [<bos>; prefix; queries; rest] as one right-padded sequence
            rows = self._split_rows(inp)
            pre = [embed(torch.tensor(self._bos + list(p), device=self.device, dtype=torch.long)) for p, _ in rows]
            post = [embed(torch.tensor(r, device=self.device, dtype=torch.long)) for _, r in rows]
            return _stack([torch.cat([a, qb, c]) for a, qb, c in zip(pre, q, post)])
        p_ids, p_mask = self._prompt_ids(inp)
        parts = [q, embed(p_ids)]
        if self._bos:
            parts.insert(0, embed(torch.tensor(self._bos, device=self.device)).expand(len(inp), -1, -1))
        ones = torch.ones(len(inp), len(self._bos) + q.shape[1], dtype=p_mask.dtype, device=self.device)
        return torch.cat(parts, 1), torch.cat([ones, p_mask], 1)

    def forward(self, inp: BrainInput) -> torch.Tensor:
        """Mean token cross-entropy of the targets (Eq. 5); scalar."""
        return self.loss_and_accuracy(inp)[0]

    def loss_and_accuracy(self, inp: BrainInput) -> tuple[torch.Tensor, int, int]:
        """(mean token CE, correct argmax target tokens, target tokens) under teacher forcing."""
        logits, gold, _ = self._target_logits(inp)
        loss = nn.functional.cross_entropy(logits.float(), gold)
        return loss, int((logits.argmax(-1) == gold).sum()), int(gold.numel())

    def target_nll(self, inp: BrainInput) -> torch.Tensor:
        """[B] each row's summed target cross-entropy under teacher forcing, -log p(target | views, prompt)
        (</s> included): the score of a candidate text, e.g. ``brain eval --rank``."""
        logits, gold, row = self._target_logits(inp)
        nll = nn.functional.cross_entropy(logits.float(), gold, reduction="none")
        return torch.zeros(len(inp), device=nll.device).index_add_(0, row, nll)

    def _target_logits(self, inp: BrainInput) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The logits of every target token under teacher forcing: (logits [N, vocab], gold ids [N], the row
        of each [N]); N: the batch's target tokens."""
        if inp.targets is None:
            raise ValueError("BrainInput.targets is required for the loss")
        if self.prompt_first:
            hidden, _, labels, _ = self._prefixed_states(inp, self._target_rows(inp.targets))
            return self._causal_logits(hidden, labels)
        embeds, mask = self.lm_inputs(inp)
        if self.decoder_only:
            return self._causal_logits(*self._causal_states(embeds, mask, self._target_rows(inp.targets)))
        labels = self._target_ids(inp.targets)
        logits = self.lm(inputs_embeds=embeds, attention_mask=mask, labels=labels).logits
        at = labels != -100
        return logits[at], labels[at], at.nonzero()[:, 0]

    def _causal_states(
        self, embeds: torch.Tensor, mask: torch.Tensor, targets: list[list[int]]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """A causal LM over each row's target embeddings after its own prompt (embeds [B, S, d_lm], mask
        [B, S] right-padded): (hidden [B, S', d_lm], labels [B, S'] of the target positions, -100 elsewhere)."""
        lengths = mask.sum(1).tolist()
        t_ids, t_mask = _pad(targets, self.tokenizer.pad_token_id, self.device)
        t_emb = self.lm.get_input_embeddings()(t_ids)  # [B, T, d_lm]
        width = max(n + len(t) for n, t in zip(lengths, targets))
        seq = embeds.new_zeros(len(targets), width, embeds.shape[-1])
        seq_mask = torch.zeros(len(targets), width, dtype=mask.dtype, device=self.device)
        labels = torch.full((len(targets), width), -100, dtype=torch.long, device=self.device)
        for b, (n, t) in enumerate(zip(lengths, targets)):
            seq[b, :n], seq[b, n : n + len(t)] = embeds[b, :n], t_emb[b, : len(t)]
            seq_mask[b, : n + len(t)] = 1
            labels[b, n : n + len(t)] = t_ids[b, : len(t)]
        return lm_states(self.lm, seq_mask, inputs_embeds=seq), labels

    def _causal_logits(
        self, hidden: torch.Tensor, labels: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Logits of the labelled tokens (labels [B, S], -100 elsewhere) from the hidden states [B, S, d_lm] of
        the positions before them, the LM head applied there alone: (logits [N, vocab], gold [N], row [N])."""
        at = labels[:, 1:] != -100  # position p - 1 predicts the token at p
        logits = self.lm.get_output_embeddings()(hidden[:, :-1][at])  # [N, vocab]
        cap = getattr(self.lm.config, "final_logit_softcapping", None)  # (Gemma)
        if cap:
            logits = torch.tanh(logits / cap) * cap
        return logits, labels[:, 1:][at], at.nonzero()[:, 0]

    def _prefix_cache(self, prefixes: list[tuple[int, ...]]) -> tuple[DynamicCache, torch.Tensor, torch.Tensor]:
        """The frozen LM over each row's ``[<bos>; prefix]``, without gradient, once per distinct prefix:
        (its KV cache, expanded to the B rows; hidden [B, P, d_lm]; mask [B, P], left-padded)."""
        unique = {p: k for k, p in enumerate(dict.fromkeys(prefixes))}
        ids, mask = _pad([self._bos + list(p) for p in unique], self.tokenizer.pad_token_id, self.device, left=True)
        with torch.no_grad():
            out = self.lm.base_model(
                input_ids=ids,
                attention_mask=mask,
                position_ids=(mask.cumsum(1) - 1).clamp(min=0),
                cache=DynamicCache(config=self.lm.config),
                use_cache=True,
            )
        rows = torch.tensor([unique[p] for p in prefixes], device=self.device)
        cache = out.cache
        cache.batch_select_indices(rows)
        return cache, out.last_hidden_state[rows], mask[rows]

    def _prefixed_states(
        self, inp: BrainInput, targets: list[list[int]] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, tuple[torch.Tensor, torch.Tensor]]:
        """``brain.prompt_first``: the LM's states of each row's ``[queries; rest; target]`` after its cached
        prefix: (hidden [B, R, d_lm], mask [B, R] right-padded, labels [B, R] of the targets or None, the
        prefix's (hidden [B, P, d_lm], mask [B, P] left-padded))."""
        rows = self._split_rows(inp)
        cache, p_hidden, p_mask = self._prefix_cache([p for p, _ in rows])
        q = self.queries(inp)
        embed = self.lm.get_input_embeddings()
        tails = [list(r) + (targets[b] if targets else []) for b, (_, r) in enumerate(rows)]
        seqs = [
            torch.cat([q[b], embed(torch.tensor(t, device=self.device, dtype=torch.long))]) for b, t in enumerate(tails)
        ]
        seq, mask = _stack(seqs)
        labels = None
        if targets:
            labels = torch.full(mask.shape, -100, dtype=torch.long, device=self.device)
            for b, ((_, r), t) in enumerate(zip(rows, targets)):
                at = q.shape[1] + len(r)
                labels[b, at : at + len(t)] = torch.tensor(t, device=self.device)
        start = p_mask.sum(1, keepdim=True)  # [B, 1] the prefix's tokens
        hidden = self.lm.base_model(
            inputs_embeds=seq,
            attention_mask=torch.cat([p_mask, mask], 1),
            position_ids=start + torch.arange(seq.shape[1], device=self.device)[None],
            cache=cache,
            use_cache=True,
        ).last_hidden_state
        return hidden, mask, labels, (p_hidden, p_mask)

    def encode(self, inp: BrainInput) -> tuple[torch.Tensor, torch.Tensor]:
        """State E_t / Imagine E_t: the frozen LM's states of queries + prompt (T5: its encoder's; a causal
        LM: its last hidden states, ``<bos>`` left out), hidden [B, m, d_lm], mask [B, m] (a prefix per row)."""
        if self.prompt_first:  # rows: queries, the prefix's tokens (no <bos>), the rest's
            hidden, mask, _, (p_hidden, p_mask) = self._prefixed_states(inp)
            n, b = self.num_queries, len(self._bos)
            rows = []
            for k in range(len(inp)):
                pre = p_hidden[k][p_mask[k].bool()][b:]
                rest = hidden[k][mask[k].bool()]
                rows.append(torch.cat([rest[:n], pre, rest[n:]]))
            return _stack(rows)
        embeds, mask = self.lm_inputs(inp)
        hidden = lm_states(self.lm, mask, inputs_embeds=embeds)
        b = len(self._bos)
        return hidden[:, b:], mask[:, b:]

    @property
    def generation_tokens(self) -> int:
        """Default greedy length: ``max_new_tokens``, or (0) the ``max_target_tokens`` it was trained on."""
        return self.cfg.max_new_tokens or self.cfg.max_target_tokens

    @torch.no_grad()
    def generate(
        self,
        inp: BrainInput,
        max_new_tokens: int | None = None,
        no_repeat_ngram: int = 0,
        repetition_penalty: float = 1.0,
    ) -> list[str]:
        """Greedy decoding of the state / imagination text; B strings. Plain by default: the labels repeat
        trigrams ("a hallway with" toward two directions), which ``no_repeat_ngram=3`` forbids (on SYN
        val_seen it cut the imagination brain's room per direction from 0.42 to 0.24); a brain that loops
        on its most frequent word ("a a a ...") can be decoded with ``no_repeat_ngram`` and a
        ``repetition_penalty`` > 1."""
        embeds, mask = self.lm_inputs(inp)
        if self.decoder_only:  # a causal LM continues each row: pads go to the left
            embeds, mask = _left_align(embeds, mask)
        ids = self.lm.generate(
            inputs_embeds=embeds,
            attention_mask=mask,
            pad_token_id=self.tokenizer.pad_token_id,
            eos_token_id=self.tokenizer.eos_token_id,
            do_sample=False,
            num_beams=1,
            max_new_tokens=max_new_tokens or self.generation_tokens,
            no_repeat_ngram_size=no_repeat_ngram,
            repetition_penalty=repetition_penalty,
        )
        texts = [s.strip() for s in self.tokenizer.batch_decode(ids, skip_special_tokens=True)]
        tidy = getattr(self.lm, "tidy_text", None)  # the MiniLM-T5's WordPiece spacing of ':' and ';'
        return [tidy(t) for t in texts] if tidy else texts


class StateEstimationBrain(Brain):
    """Left brain: estimates what is done, what to do now and the next landmark (Eqs. 1-2)."""

    kind = "state"
    system_prompt = "You are a navigation state estimator. Given the observation and the instruction, tell where the agent is in the instruction."
    task_prompt = "Answer as: done: ...; now: ...; next landmark: ..."

    def prompt_parts(self, instruction: str, candidates: list[str] | None) -> tuple[str, str, str]:
        """With :attr:`reads_captions` the task follows what the agent sees: "Around: left (...), ..."."""
        pre, mid, post = super().prompt_parts(instruction, candidates)
        if self.reads_captions and candidates is not None:
            post = f"Around: {', '.join(candidates) or 'nothing'}. {post}"
        return pre, mid, post


class ImaginationBrain(Brain):
    """Right brain: imagines what each candidate direction leads to (Eqs. 3-4)."""

    kind = "imagination"
    system_prompt = "You are a navigation imagination model. Given the observation and the instruction, imagine the places the candidate directions lead to."
    task_prompt = "Answer as: direction: what is there; ..."

    def prompt_parts(self, instruction: str, candidates: list[str] | None) -> tuple[str, str, str]:
        pre, mid, post = super().prompt_parts(instruction, candidates)
        dirs = ", ".join(candidates) if candidates else "none"
        return pre, mid, f"Candidates: {dirs}. {post}"


BRAINS = {"state": StateEstimationBrain, "imagination": ImaginationBrain}


def make_brain(kind: str, backbone: Backbone, cfg: BrainConfig, feature_dim: int) -> Brain:
    """The named brain (state | imagination), seeded by ``cfg.seed``."""
    if kind not in BRAINS:
        raise ValueError(f"unknown brain {kind!r} (choose from {', '.join(BRAINS)})")
    torch.manual_seed(cfg.seed)
    return BRAINS[kind](backbone, cfg, feature_dim)


def _left_align(embeds: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-padded rows [B, S, d] / [B, S] moved to the right end (pads first), as causal generation wants."""
    out, out_mask = torch.zeros_like(embeds), torch.zeros_like(mask)
    for b, n in enumerate(mask.sum(1).tolist()):
        if n:
            out[b, -n:], out_mask[b, -n:] = embeds[b, :n], 1
    return out, out_mask


def _pad(rows: list[list[int]], pad: int, device, left: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-pad (``left``: left-pad) id lists: ids [B, L] and mask [B, L]."""
    width = max(1, max(len(r) for r in rows))
    ids = torch.full((len(rows), width), pad, dtype=torch.long)
    mask = torch.zeros((len(rows), width), dtype=torch.long)
    for b, r in enumerate(rows):
        at = slice(width - len(r), width) if left else slice(0, len(r))
        ids[b, at] = torch.tensor(r, dtype=torch.long)
        mask[b, at] = 1
    return ids.to(device), mask.to(device)


def _stack(rows: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-pad [L_i, d] rows into [B, L, d] and their mask [B, L] (long)."""
    width = max(r.shape[0] for r in rows)
    out = rows[0].new_zeros(len(rows), width, rows[0].shape[1])
    mask = torch.zeros(len(rows), width, dtype=torch.long, device=rows[0].device)
    for b, r in enumerate(rows):
        out[b, : r.shape[0]], mask[b, : r.shape[0]] = r, 1
    return out, mask
