"""A local word-level tokenizer whose top ``n_bins`` ids are the action tokens (OpenVLA's layout).

OpenVLA reuses the 256 least-used ids at the top of Llama's vocabulary for action bins, so
``ActionTokenizer(vocab_size)`` maps bins onto ``vocab_size - 256 .. vocab_size - 1``. A small VLA
trained from scratch needs no 32k-token vocabulary: this builds one with the ``tokenizers`` library
from the words of the prompt template and the instructions, the numbers used for discretised
proprioception, the special tokens, and the action block last. Nothing comes from the Hub.

Action tokens are ordinary vocabulary entries spelled ``<act_NNN>``; the whitespace pre-tokenizer
splits ``<`` and ``>`` off, so no instruction text can ever tokenize into an action token.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from tokenizers import Tokenizer, models, normalizers, pre_tokenizers
from transformers import PreTrainedTokenizerFast

from .configuration_vla import DEFAULT_PROMPT_TEMPLATE

__all__ = [
    "ACTION_TOKEN_PREFIX",
    "SPECIAL_TOKENS",
    "VLATokenIds",
    "action_token",
    "build_vla_tokenizer",
    "check_action_vocab",
    "split_words",
    "token_ids",
]

# Fixed order: a tokenizer built here always has these at ids 0..6.
SPECIAL_TOKENS: dict[str, str] = {
    "pad": "<pad>",
    "unk": "<unk>",
    "bos": "<bos>",
    "eos": "<eos>",
    "image": "<image>",
    "begin_action": "<boa>",
    "end_action": "<eoa>",
}
ACTION_TOKEN_PREFIX = "<act_"
_NORMALIZER = normalizers.Lowercase()
_PRE_TOKENIZER = pre_tokenizers.Whitespace()


@dataclass(frozen=True)
class VLATokenIds:
    """Ids of the special tokens a VLA prompt and chunk need."""

    pad: int
    unk: int
    bos: int
    eos: int
    image: int
    begin_action: int
    end_action: int


def action_token(index: int) -> str:
    """Spelling of the ``index``-th action token (0 = lowest id of the action block)."""
    return f"{ACTION_TOKEN_PREFIX}{index:03d}>"


def split_words(text: str) -> list[str]:
    """Words exactly as the built tokenizer sees them (lowercased, split on whitespace and punctuation)."""
    return [w for w, _ in _PRE_TOKENIZER.pre_tokenize_str(_NORMALIZER.normalize_str(text))]


def _template_words(template: str) -> list[str]:
    return split_words(template.replace("{instruction}", " ").replace("{state}", " ").replace("{images}", " "))


def build_vla_tokenizer(
    texts: Iterable[str] = (),
    *,
    template: str = DEFAULT_PROMPT_TEMPLATE,
    state_bins: int = 256,
    n_bins: int = 256,
    pad_to_multiple_of: int | None = None,
) -> PreTrainedTokenizerFast:
    """Build the tokenizer: special tokens, numbers ``0..max(state_bins, 10) - 1``, words, action block.

    ``texts`` are instructions (or any text) whose words should be in the vocabulary; other words map
    to ``<unk>``. ``pad_to_multiple_of`` inserts reserved tokens before the action block so that the
    vocabulary size is a multiple of it (the action block stays on top).
    """
    if n_bins < 2 or state_bins < 1:
        raise ValueError(f"n_bins must be >= 2 and state_bins >= 1, got {n_bins} and {state_bins}")
    specials = list(SPECIAL_TOKENS.values())
    numbers = [str(i) for i in range(max(state_bins, 10))]
    words = set(_template_words(template)).union(*(split_words(text) for text in texts))
    regular = numbers + sorted(words - set(numbers) - set(specials))
    n_reserved = _reserved_count(len(specials) + len(regular) + n_bins, pad_to_multiple_of)
    reserved = [f"<reserved_{i}>" for i in range(n_reserved)]
    actions = [action_token(i) for i in range(n_bins)]
    vocab = {token: i for i, token in enumerate(specials + regular + reserved + actions)}
    backend = Tokenizer(models.WordLevel(vocab, unk_token=SPECIAL_TOKENS["unk"]))
    backend.normalizer = _NORMALIZER
    backend.pre_tokenizer = _PRE_TOKENIZER
    backend.add_special_tokens(specials)
    extra = [SPECIAL_TOKENS[k] for k in ("image", "begin_action", "end_action")]
    tokenizer = PreTrainedTokenizerFast(
        tokenizer_object=backend,
        pad_token=SPECIAL_TOKENS["pad"],
        unk_token=SPECIAL_TOKENS["unk"],
        bos_token=SPECIAL_TOKENS["bos"],
        eos_token=SPECIAL_TOKENS["eos"],
        additional_special_tokens=extra,
        padding_side="left",
    )
    check_action_vocab(tokenizer, n_bins)
    return tokenizer


def _reserved_count(size: int, multiple: int | None) -> int:
    if not multiple:
        return 0
    return -size % int(multiple)


def check_action_vocab(tokenizer: PreTrainedTokenizerFast, n_bins: int) -> None:
    """Raise unless the top ``n_bins`` ids are exactly the action tokens, in order."""
    vocab_size = len(tokenizer)
    expected = [action_token(i) for i in range(n_bins)]
    actual = tokenizer.convert_ids_to_tokens(list(range(vocab_size - n_bins, vocab_size)))
    if actual != expected:
        wrong = next(i for i, (a, e) in enumerate(zip(actual, expected, strict=True)) if a != e)
        raise ValueError(
            f"the top {n_bins} ids of the tokenizer (size {vocab_size}) must be the action tokens; id "
            f"{vocab_size - n_bins + wrong} is {actual[wrong]!r}, expected {expected[wrong]!r}"
        )


def token_ids(tokenizer: PreTrainedTokenizerFast) -> VLATokenIds:
    """Look the special tokens up, failing loudly if one is missing (it would map to <unk>)."""
    ids = {}
    for name, token in SPECIAL_TOKENS.items():
        found = tokenizer.convert_tokens_to_ids(token)
        if found is None or (found == tokenizer.unk_token_id and name != "unk"):
            raise ValueError(f"tokenizer has no {token!r} token")
        ids[name] = int(found)
    return VLATokenIds(**ids)
