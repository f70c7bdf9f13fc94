"""Tiny, randomly initialised Hugging Face models for exactness tests.

The test suite, the benchmark and the demo compare a new decoder token by token against
``model.generate(do_sample=False)``.  That comparison is only meaningful when the model is

* small enough to run on a laptop CPU in milliseconds (2 layers, hidden 64),
* built offline from a config (nothing comes from the Hub),
* *sharp*: at the default init (std 0.02) attention is almost uniform and the logits are almost
  flat, so a decoder that feeds wrong position ids or keeps stale KV-cache entries still produces
  nearly the same hidden states and often the same greedy tokens.  ``sharpness`` rescales the
  query/key projections and the LM head after init so that each head attends to a few positions and
  the next-token distribution is peaked.

The same code has to work with transformers 4.57 and 5.x, whose config classes differ in argument
names; those differences are handled here so callers never see them.
"""

from __future__ import annotations

import math
from typing import Any

import torch
import transformers
from torch import nn
from transformers import GenerationConfig, PreTrainedModel

__all__ = [
    "ARCHITECTURES",
    "arch_of",
    "MULTIMODAL_ARCHITECTURES",
    "PAD_TOKEN_ID",
    "BOS_TOKEN_ID",
    "EOS_TOKEN_ID",
    "build_tiny_model",
    "tiny_inputs",
    "constant_logits_model",
    "image_token_id",
    "num_image_tokens",
    "is_multimodal",
]

ARCHITECTURES: tuple[str, ...] = (
    "llama",
    "gpt2",
    "qwen2",
    "gemma",
    "mistral",
    "llava",
    "paligemma",
    "idefics3",
    "smolvlm",
)
MULTIMODAL_ARCHITECTURES: tuple[str, ...] = ("llava", "paligemma", "idefics3", "smolvlm")

# Special ids shared by every tiny model.  Prompts are drawn from ``[FIRST_REGULAR_ID, vocab - 1)``;
# the last id of the vocabulary is reserved as the image token (also in text-only models, to keep
# prompts identical across architectures).
PAD_TOKEN_ID = 0
BOS_TOKEN_ID = 1
EOS_TOKEN_ID = 2
FIRST_REGULAR_ID = 3

HIDDEN = 64
INTERMEDIATE = 128
LAYERS = 2
HEADS = 4
KV_HEADS = 2
MAX_POSITIONS = 1024
MISTRAL_DEFAULT_WINDOW = 16

VISION_HIDDEN = 32
VISION_INTERMEDIATE = 64
VISION_LAYERS = 2
VISION_HEADS = 4
IMAGE_SIZE = 32
PATCH_SIZE = 8
IDEFICS_SCALE_FACTOR = 2


# --------------------------------------------------------------------------------------------------
# configs
# --------------------------------------------------------------------------------------------------


def _token_kwargs() -> dict[str, int]:
    return {"pad_token_id": PAD_TOKEN_ID, "bos_token_id": BOS_TOKEN_ID, "eos_token_id": EOS_TOKEN_ID}


def _llama_like_kwargs(vocab_size: int) -> dict[str, Any]:
    return {
        "vocab_size": vocab_size,
        "hidden_size": HIDDEN,
        "intermediate_size": INTERMEDIATE,
        "num_hidden_layers": LAYERS,
        "num_attention_heads": HEADS,
        "num_key_value_heads": KV_HEADS,
        "max_position_embeddings": MAX_POSITIONS,
        # Untied so that sharpening the LM head does not also rescale the input embeddings.
        "tie_word_embeddings": False,
        **_token_kwargs(),
    }


def _text_config(arch: str, vocab_size: int, sliding_window: int | None, overrides: dict[str, Any]) -> Any:
    kw: dict[str, Any]
    if arch == "gpt2":
        kw = {
            "vocab_size": vocab_size,
            "n_positions": MAX_POSITIONS,
            "n_embd": HIDDEN,
            "n_layer": LAYERS,
            "n_head": HEADS,
            "n_inner": INTERMEDIATE,
            "tie_word_embeddings": False,
            **_token_kwargs(),
            # Like the real GPT-2, the *model* config has no pad token (generation_config does).  With
            # one, GPT-2 warns "We strongly recommend passing in an attention_mask" once a row has hit
            # EOS, because transformers 5.27 generate() drops an all-ones attention mask.
            "pad_token_id": None,
        }
        cls = transformers.GPT2Config
    elif arch in ("llama", "qwen2", "mistral", "gemma"):
        kw = _llama_like_kwargs(vocab_size)
        if arch == "gemma":
            kw["head_dim"] = HIDDEN // HEADS  # Gemma's default head_dim is 256
        if arch == "mistral":
            kw["sliding_window"] = MISTRAL_DEFAULT_WINDOW if sliding_window is None else sliding_window
        elif sliding_window is not None:
            if arch != "qwen2":
                raise ValueError(f"sliding_window is only supported for mistral and qwen2, not {arch!r}")
            kw.update(use_sliding_window=True, sliding_window=sliding_window, max_window_layers=0)
        cls = {
            "llama": transformers.LlamaConfig,
            "qwen2": transformers.Qwen2Config,
            "mistral": transformers.MistralConfig,
            "gemma": transformers.GemmaConfig,
        }[arch]
    else:  # pragma: no cover - guarded by the caller
        raise ValueError(arch)
    kw.update(overrides)
    return cls(**kw)


def _vision_kwargs() -> dict[str, Any]:
    return {
        "hidden_size": VISION_HIDDEN,
        "intermediate_size": VISION_INTERMEDIATE,
        "num_hidden_layers": VISION_LAYERS,
        "num_attention_heads": VISION_HEADS,
        "image_size": IMAGE_SIZE,
        "patch_size": PATCH_SIZE,
    }


def _multimodal_config(arch: str, vocab_size: int, sliding_window: int | None, overrides: dict[str, Any]) -> Any:
    image_id = vocab_size - 1
    text_overrides = dict(overrides.pop("text_config", None) or {})
    vision_overrides = dict(overrides.pop("vision_config", None) or {})
    if arch == "llava":
        text = _text_config("llama", vocab_size, sliding_window, text_overrides)
        vision = transformers.CLIPVisionConfig(projection_dim=VISION_HIDDEN, **{**_vision_kwargs(), **vision_overrides})
        n_img = (vision.image_size // vision.patch_size) ** 2  # "default" strategy drops CLS
        kw = {
            "vision_config": vision,
            "text_config": text,
            "image_token_index": image_id,
            "image_seq_length": n_img,
            "vision_feature_layer": -1,
            "tie_word_embeddings": False,
        }
        cls = transformers.LlavaConfig
    elif arch == "paligemma":
        text = _text_config("gemma", vocab_size, sliding_window, text_overrides)
        vision = transformers.SiglipVisionConfig(**{**_vision_kwargs(), **vision_overrides})
        kw = {
            "vision_config": vision,
            "text_config": text,
            "image_token_index": image_id,
            "vocab_size": vocab_size,
            "projection_dim": text.hidden_size,
            "hidden_size": text.hidden_size,
            "tie_word_embeddings": False,
        }
        cls = transformers.PaliGemmaConfig
    elif arch in ("idefics3", "smolvlm"):
        text = _text_config("llama", vocab_size, sliding_window, text_overrides)
        vcls = transformers.Idefics3VisionConfig if arch == "idefics3" else transformers.SmolVLMVisionConfig
        vision = vcls(**{**_vision_kwargs(), **vision_overrides})
        kw = {
            "vision_config": vision,
            "text_config": text,
            "image_token_id": image_id,
            "scale_factor": IDEFICS_SCALE_FACTOR,
            "tie_word_embeddings": False,
            "pad_token_id": PAD_TOKEN_ID,
        }
        cls = transformers.Idefics3Config if arch == "idefics3" else transformers.SmolVLMConfig
    else:  # pragma: no cover - guarded by the caller
        raise ValueError(arch)
    kw.update(overrides)
    config = cls(**kw)
    # transformers 4.57 reads the generic ids from the top-level config, 5.x from the text config.
    # Idefics3/SmolVLM in 5.x turned ``pad_token_id`` into a deprecated property: leave those alone.
    for name, value in _token_kwargs().items():
        if not isinstance(getattr(type(config), name, None), property):
            setattr(config, name, value)
    return config


def _model_class(arch: str) -> type[PreTrainedModel]:
    return {
        "llama": transformers.LlamaForCausalLM,
        "gpt2": transformers.GPT2LMHeadModel,
        "qwen2": transformers.Qwen2ForCausalLM,
        "gemma": transformers.GemmaForCausalLM,
        "mistral": transformers.MistralForCausalLM,
        "llava": transformers.LlavaForConditionalGeneration,
        "paligemma": transformers.PaliGemmaForConditionalGeneration,
        "idefics3": transformers.Idefics3ForConditionalGeneration,
        "smolvlm": transformers.SmolVLMForConditionalGeneration,
    }[arch]


# --------------------------------------------------------------------------------------------------
# sharpening
# --------------------------------------------------------------------------------------------------


def _is_vision_module(name: str) -> bool:
    return any(part in name for part in ("vision", "multi_modal_projector", "connector"))


# Query/key projections and the LM head are each multiplied by ``sharpness ** SHARPNESS_EXPONENT``,
# so attention logits grow by ``sharpness ** (2 * SHARPNESS_EXPONENT)`` (512x at the default 8).
SHARPNESS_EXPONENT = 1.5


@torch.no_grad()
def _sharpen(model: PreTrainedModel, sharpness: float) -> None:
    """Rescale the language model so attention is sharp and logits are peaked.

    * ``q_proj``/``k_proj`` (GPT-2: the q/k columns of ``c_attn``) are multiplied by
      ``sharpness ** 1.5``: each head attends to a handful of positions, so the output depends on
      *which* positions a query sees (position ids, cache contents, masks).
    * the LM head is multiplied by ``sharpness ** 1.5``: peaked next-token distributions, large
      top-1/top-2 gaps, so greedy decoding is robust to float reassociation noise.
    * Gemma multiplies embeddings by ``sqrt(hidden)``, which makes the residual stream a bigram
      model that barely reads the attention output; the embedding table is divided by
      ``min(sharpness, sqrt(hidden))`` to give attention the same weight as in Llama.

    The vision towers keep the default init.  ``sharpness == 1`` leaves the default init untouched.
    """
    if sharpness <= 0:
        raise ValueError("sharpness must be positive")
    if sharpness == 1.0:
        return
    gain = float(sharpness) ** SHARPNESS_EXPONENT
    for name, module in model.named_modules():
        if _is_vision_module(name):
            continue
        leaf = name.rsplit(".", 1)[-1]
        if leaf in ("q_proj", "k_proj") and isinstance(module, nn.Linear):
            module.weight.mul_(gain)
            if module.bias is not None:
                module.bias.mul_(gain)
        elif leaf == "c_attn" and hasattr(module, "nf"):  # GPT-2 fused Conv1D, weight [in, 3 * hidden]
            hidden = module.nf // 3
            module.weight[:, : 2 * hidden].mul_(gain)
            module.bias[: 2 * hidden].mul_(gain)
    text = _text_config_of(model)
    if text.model_type == "gemma":
        model.get_input_embeddings().weight.div_(min(float(sharpness), math.sqrt(text.hidden_size)))
    out = model.get_output_embeddings()
    if out.weight is model.get_input_embeddings().weight:
        raise RuntimeError("tiny models must have untied embeddings")
    out.weight.mul_(gain)


@torch.no_grad()
def _reserve_special_rows(model: PreTrainedModel) -> None:
    """Zero the LM-head rows of pad and image tokens so greedy decoding practically never emits them.

    A generated image token would make a re-fed sequence contain more image placeholders than image
    features; a generated pad token confuses padding logic.  With peaked logits the maximum over the
    other ids is positive, so a logit of exactly 0 never wins.
    """
    out = model.get_output_embeddings()
    vocab = out.weight.shape[0]
    rows = [PAD_TOKEN_ID, vocab - 1]
    out.weight[rows] = 0
    if getattr(out, "bias", None) is not None:
        out.bias[rows] = 0


# --------------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------------


def arch_of(model: PreTrainedModel) -> str:
    """Return the short architecture name (one of ``ARCHITECTURES``) of a tiny model."""
    model_type = model.config.model_type  # the short names are the HF model types
    if model_type not in ARCHITECTURES:
        raise ValueError(f"not a tiny-model architecture: {model_type!r}")
    return model_type


def is_multimodal(model: PreTrainedModel) -> bool:
    """Whether ``tiny_inputs`` adds image inputs (and the prompt starts with image placeholders)."""
    return arch_of(model) in MULTIMODAL_ARCHITECTURES


def _text_config_of(model: PreTrainedModel) -> Any:
    return model.config.get_text_config()


def image_token_id(model: PreTrainedModel) -> int:
    """Image placeholder id of a multimodal tiny model (the last id of the vocabulary)."""
    cfg = model.config
    for name in ("image_token_id", "image_token_index"):
        value = getattr(cfg, name, None)
        if value is not None:
            return int(value)
    raise ValueError("model has no image token")


def num_image_tokens(model: PreTrainedModel) -> int:
    """Number of image placeholders one image occupies in the prompt."""
    arch = arch_of(model)
    vision = model.config.vision_config
    patches = (vision.image_size // vision.patch_size) ** 2
    if arch in ("llava", "paligemma"):
        return patches
    if arch in ("idefics3", "smolvlm"):
        return patches // model.config.scale_factor**2
    raise ValueError(f"{arch} is not multimodal")


def build_tiny_model(
    arch: str,
    *,
    vocab_size: int = 512,
    seed: int = 0,
    sharpness: float = 8.0,
    dtype: torch.dtype = torch.float32,
    sliding_window: int | None = None,
    attn_implementation: str | None = None,
    **overrides: Any,
) -> PreTrainedModel:
    """Build a tiny random model of ``arch`` in eval mode.

    ``overrides`` are passed to the (top-level) config; for multimodal models ``text_config=`` and
    ``vision_config=`` dicts update the sub-configs.  Weights are initialised in float32 under
    ``torch.manual_seed(seed)`` and then cast to ``dtype``, so a float64 model is the float32 model
    in higher precision.  ``attn_implementation`` (e.g. ``"eager"``) is needed for
    ``output_attentions=True``.
    """
    if arch not in ARCHITECTURES:
        raise ValueError(f"unknown architecture {arch!r}; choose from {ARCHITECTURES}")
    if vocab_size < 16:
        raise ValueError("vocab_size must be at least 16")
    overrides = dict(overrides)
    if arch in MULTIMODAL_ARCHITECTURES:
        config = _multimodal_config(arch, vocab_size, sliding_window, overrides)
    else:
        config = _text_config(arch, vocab_size, sliding_window, overrides)
    if attn_implementation is not None:
        config._attn_implementation = attn_implementation
    torch.manual_seed(seed)
    model = _model_class(arch)(config)
    model.eval()
    _sharpen(model, sharpness)
    _reserve_special_rows(model)
    model.to(dtype)
    model.generation_config = GenerationConfig(
        pad_token_id=PAD_TOKEN_ID,
        bos_token_id=BOS_TOKEN_ID,
        eos_token_id=EOS_TOKEN_ID,
        do_sample=False,
    )
    return model


def constant_logits_model(arch: str = "llama", *, token_id: int | None = None, **kwargs: Any) -> PreTrainedModel:
    """A tiny model whose logits ignore the input: every position predicts ``token_id``.

    The LM head weight is zeroed and a bias is added (``logits = 0 @ h + b``), so greedy decoding
    emits ``token_id`` forever.  A parallel (Jacobi-style) decoder must converge on it in one or two
    passes, which makes this a cheap test of its fixed-point logic.
    """
    model = build_tiny_model(arch, **kwargs)
    head = model.get_output_embeddings()
    vocab, _ = head.weight.shape
    if token_id is None:
        token_id = FIRST_REGULAR_ID + 4
    if not 0 <= token_id < vocab:
        raise ValueError(f"token_id {token_id} outside the vocabulary")
    ref = head.weight
    gen = torch.Generator().manual_seed(0)
    bias = torch.randn(vocab, generator=gen, dtype=torch.float32).to(ref.dtype)
    bias[token_id] = bias.max() + 4.0
    head.weight = nn.Parameter(torch.zeros_like(ref))
    head.bias = nn.Parameter(bias)
    return model


def tiny_inputs(
    model: PreTrainedModel,
    batch_size: int = 1,
    prompt_len: int = 8,
    seed: int = 0,
    padding: bool = False,
) -> dict[str, torch.Tensor]:
    """Random ``generate()`` kwargs for a tiny model.

    ``prompt_len`` counts text tokens; multimodal prompts additionally start with one image's worth
    of placeholders (``num_image_tokens(model)``) and come with matching ``pixel_values`` (plus
    ``token_type_ids`` for PaliGemma and ``pixel_attention_mask`` for Idefics3/SmolVLM).  With
    ``padding=True`` rows have different lengths (row 0 is the longest) and are left padded with
    ``PAD_TOKEN_ID``.
    """
    if prompt_len < 1 or batch_size < 1:
        raise ValueError("batch_size and prompt_len must be positive")
    arch = arch_of(model)
    vocab = _text_config_of(model).vocab_size
    gen = torch.Generator().manual_seed(seed)
    text = torch.randint(FIRST_REGULAR_ID, vocab - 1, (batch_size, prompt_len), generator=gen)
    lengths = [prompt_len] * batch_size
    if padding and batch_size > 1:
        # Spread lengths over [ceil(prompt_len / 2), prompt_len], longest first.
        shortest = max(1, math.ceil(prompt_len / 2))
        lengths = [prompt_len - (i * (prompt_len - shortest)) // (batch_size - 1) for i in range(batch_size)]
        if prompt_len > 1 and lengths[-1] == prompt_len:
            lengths[-1] = prompt_len - 1
    multimodal = arch in MULTIMODAL_ARCHITECTURES
    n_img = num_image_tokens(model) if multimodal else 0
    total = n_img + prompt_len
    input_ids = torch.full((batch_size, total), PAD_TOKEN_ID, dtype=torch.long)
    attention_mask = torch.zeros((batch_size, total), dtype=torch.long)
    for row, n in enumerate(lengths):
        start = total - (n_img + n)
        if n_img:
            input_ids[row, start : start + n_img] = image_token_id(model)
        input_ids[row, start + n_img :] = text[row, prompt_len - n :]
        attention_mask[row, start:] = 1
    out: dict[str, torch.Tensor] = {"input_ids": input_ids, "attention_mask": attention_mask}
    if not multimodal:
        return out

    dtype = next(model.parameters()).dtype
    vision = model.config.vision_config
    size = vision.image_size
    pixels = torch.randn((batch_size, vision.num_channels, size, size), generator=gen).to(dtype)
    if arch in ("idefics3", "smolvlm"):
        out["pixel_values"] = pixels[:, None]  # (batch, images per sample, C, H, W)
        out["pixel_attention_mask"] = torch.ones((batch_size, 1, size, size), dtype=torch.bool)
    else:
        out["pixel_values"] = pixels
    if arch == "paligemma":
        # 0 = prefix (image + prompt, attended bidirectionally), 1 = generated suffix.
        out["token_type_ids"] = torch.zeros_like(input_ids)
    return out
