"""Offline tokenizer for the embedded T5: a BPE model trained with ``tokenizers`` on train text.

The vocabulary follows T5's layout: ``<pad>`` = 0, ``</s>`` = 1, ``<unk>`` = 2, the alphabet (the
training text's characters and those of ``ALPHABET``), the learned merges, then the sentinels
``<extra_id_{N-1}>`` ... ``<extra_id_0>`` at the top (so ``<extra_id_0>`` is the last id, as in T5).
Text is NFKC-normalised and lower-cased; every encoded sequence ends with ``</s>``. It is saved in the
Hugging Face format (``tokenizer.json`` + ``tokenizer_config.json``), so ``AutoTokenizer.from_pretrained(dir)``
loads it like any local checkpoint's tokenizer. ``brain_config.TOKENIZER_MODEL`` names the model trained here.
"""

from __future__ import annotations

from collections.abc import Iterable

from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, processors, trainers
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
    """Train a T5-layout BPE tokenizer of at most ``vocab_size`` tokens (sentinels included).

    BPE, not the Unigram model of T5's SentencePiece: on the small, repetitive corpora here (SYN's labels
    have ~330 distinct words) the ``tokenizers`` UnigramTrainer stops at ~450 pieces whatever
    ``vocab_size`` asks and spells frequent words letter by letter ("with" -> "▁wi t h", "large" ->
    "▁ l a r g e"), so most imagination labels outran the brains' ``max_target_tokens``; BPE merges up to
    whole words. The same texts give the same ids in every process (the alphabet is sorted)."""
    if vocab_size <= len(SPECIALS) + extra_ids + len(ALPHABET) + 16:
        raise ValueError(f"vocab_size {vocab_size} leaves no room for pieces next to {extra_ids} sentinels")
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    # punctuation apart from its word ("table;" -> "▁table" ";"), so a word has one piece wherever it stands
    tok.pre_tokenizer = pre_tokenizers.Sequence(
        [
            pre_tokenizers.Metaspace(replacement="▁", prepend_scheme="always", split=True),
            pre_tokenizers.Punctuation(behavior="isolated"),
        ]
    )
    tok.decoder = decoders.Metaspace(replacement="▁", prepend_scheme="always", split=True)
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size - extra_ids,
        special_tokens=list(SPECIALS),
        initial_alphabet=list(ALPHABET),
        show_progress=False,
    )
    tok.train_from_iterator(texts, trainer)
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


def sentinel_ids(tokenizer, n: int) -> list[int]:
    """Ids of ``<extra_id_0>`` ... ``<extra_id_{n-1}>``; ValueError if the tokenizer lacks them."""
    ids = [tokenizer.convert_tokens_to_ids(sentinel(k)) for k in range(n)]
    if any(i is None or i == tokenizer.unk_token_id for i in ids):
        raise ValueError(f"tokenizer has fewer than {n} sentinel tokens <extra_id_k>")
    return ids
