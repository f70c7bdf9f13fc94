"""FAST in miniature, as a processor that ``AutoProcessor.from_pretrained(folder, trust_remote_code=True)`` loads.

pi0_fast loads its action tokenizer by name (``physical-intelligence/fast`` on the Hub: a processor whose
code travels with its files) and reads three things of it: ``bpe_tokenizer``, ``min_token`` and ``scale``.
This one has the same interface and the same method (DCT over time per action dimension, scaled and
rounded, then BPE over the coefficients written as characters), fitted in seconds on a few chunks, so that
a reduced pi0_fast saves and loads like a real one with nothing from the Hub. ``save_pretrained`` copies
this file beside the tokenizer, which is why it imports nothing from pdvla_generate.
"""

from __future__ import annotations

import numpy as np
from scipy.fft import dct
from tokenizers import Tokenizer, decoders, models, trainers
from transformers import PreTrainedTokenizerFast, ProcessorMixin

__all__ = ["TinyFastProcessor"]


class TinyFastProcessor(ProcessorMixin):
    """Action chunks ``[time, dim]`` to FAST token ids (``__call__``); pi0_fast decodes with the attributes."""

    def __init__(self, bpe_tokenizer: PreTrainedTokenizerFast, scale: float = 10.0, min_token: int = 0) -> None:
        self.scale = float(scale)
        self.min_token = int(min_token)
        super().__init__(bpe_tokenizer)

    @property
    def vocab_size(self) -> int:
        return len(self.bpe_tokenizer)

    @classmethod
    def fit(cls, chunks: np.ndarray, vocab_size: int = 256, scale: float = 10.0) -> TinyFastProcessor:
        """Fit the BPE merges on the rounded DCT coefficients of ``chunks`` ``[N, time, dim]``."""
        coefficients = _coefficients(chunks, scale)
        min_token = int(coefficients.min())
        span = int(coefficients.max()) - min_token + 1
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size, initial_alphabet=[chr(i) for i in range(span)], show_progress=False
        )
        bpe = Tokenizer(models.BPE())
        bpe.decoder = decoders.Fuse()
        bpe.train_from_iterator([_text(c, min_token) for c in coefficients], trainer=trainer)
        tokenizer = PreTrainedTokenizerFast(tokenizer_object=bpe, clean_up_tokenization_spaces=False)
        return cls(tokenizer, scale=scale, min_token=min_token)

    def __call__(self, chunks: np.ndarray) -> list[list[int]]:
        """Action token ids of each ``[time, dim]`` chunk (coefficients below the fitted range are clipped)."""
        coefficients = np.maximum(_coefficients(chunks, self.scale), self.min_token)
        return [self.bpe_tokenizer.encode(_text(c, self.min_token), add_special_tokens=False) for c in coefficients]


def _coefficients(chunks: np.ndarray, scale: float) -> np.ndarray:
    coefficients = dct(np.asarray(chunks, dtype=np.float64), axis=1, norm="ortho")
    return np.round(coefficients * scale).astype(np.int64).reshape(len(coefficients), -1)


def _text(coefficients: np.ndarray, min_token: int) -> str:
    return "".join(chr(int(c) - min_token) for c in coefficients)
