"""A randomly initialised, reduced LeRobot pi0_fast that builds offline, for exactness tests and benchmarks.

pi0_fast's constructor downloads the PaliGemma tokenizer and the FAST action tokenizer from the Hub and
builds a 2B-parameter PaliGemma. Here the text tokenizer is a local ``tokenizers`` word-level tokenizer of
PaliGemma's vocabulary size (257,152, so the action-token arithmetic is the real one), the action tokenizer
is a small DCT + BPE tokenizer with the FAST interface that pi0_fast's detokenizer reads (``bpe_tokenizer``,
``min_token``, ``scale``), and the language and vision towers are shrunk to a few thousand parameters
while pi0_fast builds them. As in :mod:`pdvla_generate.tiny`, ``sharpness`` rescales the attention and
the tied LM head so that wrong positions or masks change the greedy tokens; ``end_bias`` makes the
end-of-action marker "|" likely enough for the batch-wide stopping rule to be exercised.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.policies.pi0_fast import modeling_pi0_fast
from lerobot.policies.pi0_fast.configuration_pi0_fast import PI0FastConfig
from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from scipy.fft import dct
from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
from transformers import PreTrainedTokenizerFast

__all__ = [
    "IMAGE_KEY",
    "PALIGEMMA_VOCAB_SIZE",
    "TinyFastActionTokenizer",
    "build_tiny_pi0_fast",
    "random_batch",
    "save_text_tokenizer",
]

PALIGEMMA_VOCAB_SIZE = 257_152
IMAGE_KEY = "observation.images.top"
SPECIALS = ("<pad>", "<eos>", "<bos>", "<unk>")
WORDS = ("Action", ":", "|", "Task", "State", ";", "\n", "pick", "place", "the", "cube", "up")


def save_text_tokenizer(folder: Path) -> Path:
    """A word-level stand-in for the PaliGemma tokenizer (same vocabulary size), saved where AutoTokenizer finds it."""
    names = [*SPECIALS, *WORDS, *(str(i) for i in range(256))]
    names += [f"<unused{i}>" for i in range(PALIGEMMA_VOCAB_SIZE - len(names))]
    model = models.WordLevel({name: i for i, name in enumerate(names)}, unk_token="<unk>")
    tokenizer = Tokenizer(model)
    tokenizer.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tokenizer, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>", unk_token="<unk>"
    )
    fast.save_pretrained(folder)
    return folder


class TinyFastActionTokenizer:
    """FAST in miniature: DCT over time per dimension, scaled and rounded, then BPE over the coefficients as text."""

    def __init__(self, chunks: np.ndarray, vocab_size: int = 256, scale: float = 10.0) -> None:
        self.scale = scale
        coefficients = self._coefficients(chunks)
        self.min_token = int(coefficients.min())
        span = int(coefficients.max()) - self.min_token + 1
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size, initial_alphabet=[chr(i) for i in range(span)], show_progress=False
        )
        bpe = Tokenizer(models.BPE())
        bpe.decoder = decoders.Fuse()
        bpe.train_from_iterator([self._text(c) for c in coefficients], trainer=trainer)
        self.bpe_tokenizer = PreTrainedTokenizerFast(tokenizer_object=bpe, clean_up_tokenization_spaces=False)
        self.vocab_size = len(self.bpe_tokenizer)

    def _coefficients(self, chunks: np.ndarray) -> np.ndarray:
        coefficients = dct(np.asarray(chunks, dtype=np.float64), axis=1, norm="ortho")
        return np.round(coefficients * self.scale).astype(np.int64).reshape(len(chunks), -1)

    def _text(self, coefficients: np.ndarray) -> str:
        return "".join(chr(int(c) - self.min_token) for c in coefficients)

    def __call__(self, chunks: np.ndarray) -> list[list[int]]:
        """Action token ids of each ``[time, dim]`` chunk (coefficients outside the fitted range are clipped)."""
        coefficients = np.maximum(self._coefficients(chunks), self.min_token)
        return [self.bpe_tokenizer.encode(self._text(c), add_special_tokens=False) for c in coefficients]


@contextlib.contextmanager
def _reduced_paligemma(width: int, depth: int, image_size: int) -> Iterator[None]:
    """While pi0_fast builds, its Gemma variant is ``width`` wide and its SigLIP tower is one tiny layer."""
    heads, head_dim = 2, max(4, width // 2)
    gemma = modeling_pi0_fast.GemmaConfig(
        width=width, depth=depth, mlp_dim=2 * width, num_heads=heads, num_kv_heads=1, head_dim=head_dim
    )
    build = modeling_pi0_fast.PaliGemmaForConditionalGenerationWithPiGemma

    def shrunk(config: Any) -> Any:
        vision = config.vision_config
        vision.hidden_size, vision.intermediate_size, vision.num_hidden_layers = 16, 32, 1
        vision.num_attention_heads, vision.image_size, vision.patch_size = 2, image_size, image_size // 2
        vision.projection_dim = width
        return build(config)

    with (
        mock.patch.object(modeling_pi0_fast, "get_gemma_config", lambda variant: gemma),
        mock.patch.object(modeling_pi0_fast, "PaliGemmaForConditionalGenerationWithPiGemma", shrunk),
    ):
        yield


def _sharpen(policy: PI0FastPolicy, sharpness: float, end_bias: float) -> None:
    """Peaked attention and logits (see the module docstring); a longer "|" row of the LM head makes "|" likelier."""
    paligemma = policy.model.paligemma_with_expert.paligemma
    with torch.no_grad():
        for layer in paligemma.model.language_model.layers:
            layer.self_attn.q_proj.weight.mul_(sharpness)
            layer.self_attn.k_proj.weight.mul_(sharpness)
        paligemma.model.language_model.get_input_embeddings().weight.mul_(sharpness)
        paligemma.lm_head.weight.mul_(sharpness)
        end = policy._paligemma_tokenizer.convert_tokens_to_ids("|")
        paligemma.lm_head.weight[end].mul_(end_bias)


def build_tiny_pi0_fast(
    folder: Path,
    *,
    action_dim: int = 3,
    chunk_size: int = 4,
    max_decoding_steps: int = 24,
    width: int = 32,
    depth: int = 2,
    image_size: int = 16,
    tokenizer_max_length: int = 12,
    sharpness: float = 4.0,
    end_bias: float = 1.0,
    seed: int = 0,
) -> PI0FastPolicy:
    """A random pi0_fast (greedy, KV cache) whose tokenizers live in ``folder``; nothing touches the Hub."""
    text_tokenizer = save_text_tokenizer(Path(folder) / "paligemma_tokenizer")
    chunks = np.random.default_rng(seed).uniform(-1, 1, size=(64, chunk_size, action_dim))
    action_tokenizer = TinyFastActionTokenizer(chunks)
    config = PI0FastConfig(
        device="cpu",
        dtype="float32",
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        max_state_dim=8,
        max_action_dim=8,
        image_resolution=(image_size, image_size),
        tokenizer_max_length=tokenizer_max_length,
        max_decoding_steps=max_decoding_steps,
        text_tokenizer_name=str(text_tokenizer),
        action_tokenizer_name="local-tiny-fast",
        validate_action_token_prefix=False,
        input_features={
            IMAGE_KEY: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)),
            OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(action_dim,)),
        },
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
    )
    torch.manual_seed(seed)
    processor = mock.Mock()
    processor.from_pretrained.return_value = action_tokenizer
    with _reduced_paligemma(width, depth, image_size), mock.patch.object(modeling_pi0_fast, "AutoProcessor", processor):
        policy = PI0FastPolicy(config)
    _sharpen(policy, sharpness, end_bias)
    return policy.eval()


def random_batch(
    policy: PI0FastPolicy, batch_size: int, seed: int, lengths: Sequence[int] | None = None
) -> dict[str, torch.Tensor]:
    """A preprocessed observation batch: images in [0, 1] and right-padded prompts of ``lengths`` valid tokens."""
    generator = torch.Generator().manual_seed(seed)
    config = policy.config
    size = config.tokenizer_max_length
    lengths = list(lengths) if lengths is not None else torch.randint(2, size + 1, (batch_size,), generator=generator)
    tokens = torch.randint(4, 4 + len(WORDS) + 256, (batch_size, size), generator=generator)
    masks = torch.arange(size)[None, :] < torch.as_tensor(lengths)[:, None]
    tokens = torch.where(masks, tokens, torch.zeros_like(tokens))
    shape = config.input_features[IMAGE_KEY].shape
    return {
        IMAGE_KEY: torch.rand((batch_size, *shape), generator=generator),
        OBS_STATE: torch.rand((batch_size, config.input_features[OBS_STATE].shape[0]), generator=generator),
        OBS_LANGUAGE_TOKENS: tokens,
        OBS_LANGUAGE_ATTENTION_MASK: masks,
    }
