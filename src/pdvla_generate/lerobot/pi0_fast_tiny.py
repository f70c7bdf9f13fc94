"""A randomly initialised, reduced LeRobot pi0_fast that builds offline, for exactness tests and benchmarks.

pi0_fast's constructor downloads the PaliGemma tokenizer and the FAST action tokenizer from the Hub and
builds a 2B-parameter PaliGemma. Here the text tokenizer is a local ``tokenizers`` word-level tokenizer of
PaliGemma's vocabulary size (257,152, so the action-token arithmetic is the real one), the action tokenizer
is a small DCT + BPE processor with the FAST interface that pi0_fast's detokenizer reads (``bpe_tokenizer``,
``min_token``, ``scale``; :mod:`.processing_tiny_fast`, loaded by ``AutoProcessor`` as the real one is),
and the language and vision towers are shrunk to a few thousand parameters while pi0_fast builds them
(:func:`tiny_architecture`). :func:`save_tiny_pi0_fast` writes a LeRobot checkpoint (weights, config,
processors) that ``from_pretrained`` and LeRobot's policy server load inside :func:`tiny_architecture_of`.

As in :mod:`pdvla_generate.tiny`, ``sharpness`` rescales the attention and
the tied LM head so that wrong positions or masks change the greedy tokens; ``end_bias`` makes the
end-of-action marker "|" likely enough for the batch-wide stopping rule to be exercised.
"""

from __future__ import annotations

import contextlib
import json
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
from tokenizers import Tokenizer, models, pre_tokenizers
from transformers import PreTrainedTokenizerFast

from ..io import atomic_write_json
from .processing_tiny_fast import TinyFastProcessor

__all__ = [
    "IMAGE_KEY",
    "PALIGEMMA_VOCAB_SIZE",
    "build_tiny_pi0_fast",
    "random_batch",
    "save_action_tokenizer",
    "save_tiny_pi0_fast",
    "tiny_architecture",
    "tiny_architecture_of",
    "save_text_tokenizer",
]

PALIGEMMA_VOCAB_SIZE = 257_152
IMAGE_KEY = "observation.images.top"
SPECIALS = ("<pad>", "<eos>", "<bos>", "<unk>")
WORDS = ("Action", ":", "|", "Task", "State", ";", "\n", "pick", "place", "the", "cube", "up")


def save_action_tokenizer(folder: Path, chunk_size: int, action_dim: int, seed: int = 0) -> Path:
    """A :class:`TinyFastProcessor` fitted on random chunks, saved with its code (``AutoProcessor`` loads it)."""
    chunks = np.random.default_rng(seed).uniform(-1, 1, size=(64, chunk_size, action_dim))
    TinyFastProcessor.register_for_auto_class("AutoProcessor")
    TinyFastProcessor.fit(chunks).save_pretrained(folder)
    return folder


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


@contextlib.contextmanager
def tiny_architecture(width: int, depth: int, image_size: int) -> Iterator[None]:
    """While pi0_fast builds (or loads), its Gemma variant is ``width`` wide and its SigLIP tower is one tiny
    layer: LeRobot knows only the 300M and 2B variants, so a reduced one exists only inside this context."""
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
    image_key: str = IMAGE_KEY,
    image_shape: tuple[int, int, int] | None = None,
    state_dim: int | None = None,
) -> PI0FastPolicy:
    """A random pi0_fast (greedy, KV cache) whose tokenizers live in ``folder``; nothing touches the Hub.
    The camera image is ``image_shape`` (default square, ``image_size``); pi0_fast resizes it to
    ``image_size`` itself."""
    text_tokenizer = save_text_tokenizer(Path(folder) / "paligemma_tokenizer")
    action_tokenizer = save_action_tokenizer(Path(folder) / "fast_tokenizer", chunk_size, action_dim, seed)
    image_shape = image_shape or (3, image_size, image_size)
    state_dim = action_dim if state_dim is None else state_dim
    config = PI0FastConfig(
        device="cpu",
        dtype="float32",
        chunk_size=chunk_size,
        n_action_steps=chunk_size,
        max_state_dim=max(8, state_dim),
        max_action_dim=max(8, action_dim),
        image_resolution=(image_size, image_size),
        tokenizer_max_length=tokenizer_max_length,
        max_decoding_steps=max_decoding_steps,
        text_tokenizer_name=str(text_tokenizer),
        action_tokenizer_name=str(action_tokenizer),
        validate_action_token_prefix=False,
        input_features={
            image_key: PolicyFeature(type=FeatureType.VISUAL, shape=tuple(image_shape)),
            OBS_STATE: PolicyFeature(type=FeatureType.STATE, shape=(state_dim,)),
        },
        output_features={ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(action_dim,))},
    )
    torch.manual_seed(seed)
    with tiny_architecture(width, depth, image_size):
        policy = PI0FastPolicy(config)
    _sharpen(policy, sharpness, end_bias)
    policy.tiny_architecture = {"width": width, "depth": depth, "image_size": image_size}  # for save_tiny_pi0_fast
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


ARCHITECTURE_FILE = "tiny_architecture.json"


def save_tiny_pi0_fast(policy: PI0FastPolicy, folder: Path, stats: dict[str, dict[str, Any]]) -> Path:
    """A :func:`build_tiny_pi0_fast` policy as a LeRobot checkpoint: weights and config, its pre/post-processors
    (normalising with ``stats``) and the reduced sizes it was built with."""
    from lerobot.policies.factory import make_pre_post_processors

    folder = Path(folder)
    policy.save_pretrained(folder)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, dataset_stats=stats)
    preprocessor.save_pretrained(folder)
    postprocessor.save_pretrained(folder)
    _keep_text_tokenizer_name(folder / "policy_preprocessor.json", policy.config.text_tokenizer_name)
    sizes = getattr(policy, "tiny_architecture", None)
    if sizes is None:
        raise ValueError("save_tiny_pi0_fast saves policies made by build_tiny_pi0_fast (they record their reduced "
                         "sizes); save any other pi0_fast with its own save_pretrained")  # fmt: skip
    atomic_write_json(folder / ARCHITECTURE_FILE, sizes)
    return folder


def _keep_text_tokenizer_name(path: Path, name: str) -> None:
    """LeRobot 0.6's action-tokenizer step does not save ``paligemma_tokenizer_name`` (its ``get_config``
    omits it), so a reload asks the Hub for the default PaliGemma tokenizer; write it into the saved step."""
    pipeline = json.loads(path.read_text())
    for step in pipeline["steps"]:
        if step.get("registry_name") == "action_tokenizer_processor":
            step.setdefault("config", {})["paligemma_tokenizer_name"] = name
    atomic_write_json(path, pipeline)


def tiny_architecture_of(folder: Path) -> contextlib.AbstractContextManager[None]:
    """The :func:`tiny_architecture` a checkpoint of :func:`save_tiny_pi0_fast` needs to load."""
    path = Path(folder) / ARCHITECTURE_FILE
    if not path.exists():
        raise FileNotFoundError(f"{folder} has no {ARCHITECTURE_FILE}: it is not a save_tiny_pi0_fast checkpoint")
    return tiny_architecture(**json.loads(path.read_text()))
