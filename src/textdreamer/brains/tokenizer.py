"""Offline tokenizer for the embedded T5: a Unigram model trained with ``tokenizers`` on train text.

The vocabulary follows T5's layout: ``<pad>`` = 0, ``</s>`` = 1, ``<unk>`` = 2, the learned pieces, the
characters of ``ALPHABET`` the pieces lack, then the sentinels ``<extra_id_{N-1}>`` ... ``<extra_id_0>``
at the top (so ``<extra_id_0>`` is the last id, as in T5). Text is NFKC-normalised and lower-cased; every
encoded sequence ends with ``</s>``. It is saved in the Hugging Face format (``tokenizer.json`` +
``tokenizer_config.json``), so ``AutoTokenizer.from_pretrained(dir)`` loads it like any local checkpoint's
tokenizer.
"""

from __future__ import annotations

import json
from collections.abc import Iterable

from tokenizers import AddedToken, Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
from transformers import PreTrainedTokenizerFast

SPECIALS = ("<pad>", "</s>", "<unk>")
# characters the vocabulary holds whether the training text has them or not: the brains' labels and
# prompts are written with them ("done: ...; now: ...", "left: a kitchen; ahead: ..."), and an <unk> in
# their place is dropped from the generated text (SYN and R2R instructions have no ':' or ';')
ALPHABET = ":;,.'?!-"


def sentinel(k: int) -> str:
    """The k-th T5 sentinel token string."""
    return f"<extra_id_{k}>"


def train_tokenizer(texts: Iterable[str], vocab_size: int, extra_ids: int) -> PreTrainedTokenizerFast:
    """Train a T5-style Unigram tokenizer of at most ``vocab_size`` tokens (sentinels included)."""
    if vocab_size <= len(SPECIALS) + extra_ids + len(ALPHABET) + 16:
        raise ValueError(f"vocab_size {vocab_size} leaves no room for pieces next to {extra_ids} sentinels")
    tok = Tokenizer(models.Unigram())
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="always", split=True)
    tok.decoder = decoders.Metaspace(replacement="▁", prepend_scheme="always", split=True)
    trainer = trainers.UnigramTrainer(
        vocab_size=vocab_size - extra_ids - len(ALPHABET),
        special_tokens=list(SPECIALS),
        unk_token="<unk>",
        show_progress=False,
    )
    tok.train_from_iterator(texts, trainer)
    tok.model = _canonical(tok)
    tok.add_tokens([AddedToken(c, normalized=True) for c in ALPHABET if tok.token_to_id(c) is None])
    sentinels = [sentinel(k) for k in range(extra_ids)]
    tok.add_special_tokens(sentinels[::-1])  # <extra_id_0> gets the highest id
    tok.post_processor = processors.TemplateProcessing(
        single=["$A", "</s>"], pair=["$A", "</s>", "$B", "</s>"], special_tokens=[("</s>", tok.token_to_id("</s>"))]
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=tok,
        pad_token="<pad>",
        eos_token="</s>",
        unk_token="<unk>",
        additional_special_tokens=sentinels,
    )


def _canonical(tok: Tokenizer) -> models.Unigram:
    """The trained Unigram model in a canonical form: scores rounded to 1e-6 and pieces ordered
    specials first, then by (score desc, piece). The trainer sums in hash-map order, which varies
    from run to run in the last bits of the scores and in the order of ties; this makes the ids
    (and so the LM) a function of the texts alone."""
    model = json.loads(tok.to_str())["model"]
    vocab = [(piece, round(score, 6)) for piece, score in model["vocab"]]
    head = [v for v in vocab if v[0] in SPECIALS]
    head.sort(key=lambda v: SPECIALS.index(v[0]))
    rest = sorted((v for v in vocab if v[0] not in SPECIALS), key=lambda v: (-v[1], v[0]))
    return models.Unigram(head + rest, unk_id=SPECIALS.index("<unk>"), byte_fallback=False)


def sentinel_ids(tokenizer, n: int) -> list[int]:
    """Ids of ``<extra_id_0>`` ... ``<extra_id_{n-1}>``; ValueError if the tokenizer lacks them."""
    ids = [tokenizer.convert_tokens_to_ids(sentinel(k)) for k in range(n)]
    if any(i is None or i == tokenizer.unk_token_id for i in ids):
        raise ValueError(f"tokenizer has fewer than {n} sentinel tokens <extra_id_k>")
    return ids
