"""Jacobi decoding for LeRobot's pi0_fast: same action tokens as its greedy loop, fewer sequential passes.

pi0_fast (PaliGemma with FAST action tokens) decodes its chunk in ``PI0FastPytorch.sample_actions_fast_kv_cache``,
one token per forward pass, outside transformers' generate. :func:`enable_jacobi` replaces that method on
one policy's model by :class:`JacobiSampleActions`, which

* prefills exactly as pi0_fast does: images, prompt (right-padded), BOS; position ids from the cumulative
  pad mask; its prefix attention (bidirectional over images and prompt, pads masked),
* verifies each Jacobi window with :class:`Pi0FastBlocks`: window tokens attend causally among
  themselves, to every earlier action token and to every valid prefix position, at the positions
  pi0_fast's cached steps would give them,
* stops under pi0_fast's rule (every row has emitted "|") and returns its zero-filled token buffer,

so ``predict_action_chunk``, ``select_action``, detokenization and lerobot-eval run unchanged.
"""

from __future__ import annotations

import os
import types
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from lerobot.policies.common.vla_utils import prepare_attention_masks_4d
from lerobot.policies.pi0_fast.modeling_pi0_fast import PI0FastPolicy, PI0FastPytorch
from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

from ..cache import cache_length, rollback
from ..guesses import InitSpec
from ..jacobi import JacobiOptions, check_horizon
from ..stats import remember
from .token_decoding import check_decoding, decode_action_tokens

__all__ = [
    "END_OF_ACTION",
    "JacobiSampleActions",
    "Pi0FastBlocks",
    "action_token_ids",
    "disable_from_environment",
    "enable_from_environment",
    "enable_jacobi",
    "is_jacobi_enabled",
    "sampler_inputs",
    "window_mask",
    "window_positions",
]

END_OF_ACTION = "|"
PATCHED = "sample_actions_fast_kv_cache"


def window_positions(prefix_pad: torch.Tensor, past: int, r: int) -> torch.LongTensor:
    """Position ids ``[batch, r]`` of a window on a cache of ``past`` positions (prefix, then action tokens).

    pi0_fast counts only valid positions: the prefix holds ``prefix_pad.sum()`` of them per row (prompt
    padding sits before BOS), and every action token is valid.
    """
    generated = past - prefix_pad.shape[1]
    valid = prefix_pad.sum(dim=1, keepdim=True)
    return (valid + generated + torch.arange(r, device=prefix_pad.device)).long()


def window_mask(prefix_pad: torch.Tensor, past: int, r: int) -> torch.BoolTensor:
    """Which keys ``[batch, r, past + r]`` each window token may attend to: valid prefix, earlier actions, itself."""
    batch, generated = prefix_pad.shape[0], past - prefix_pad.shape[1]
    history = torch.cat([prefix_pad, prefix_pad.new_ones((batch, generated))], dim=1)
    causal = torch.ones((r, r), dtype=torch.bool, device=prefix_pad.device).tril()
    return torch.cat([history[:, None, :].expand(batch, r, past), causal.expand(batch, r, r)], dim=2)


class Pi0FastBlocks:
    """pi0_fast's PaliGemma on the prefilled cache, as a :class:`~pdvla_generate.fixed_point.BlockModel`."""

    def __init__(self, model: PI0FastPytorch, cache: Any, prefix_pad: torch.Tensor, dtype: torch.dtype) -> None:
        self.model = model
        self.cache = cache
        self.prefix_pad = prefix_pad.bool()
        self.dtype = dtype

    def positions(self, past: int, r: int) -> torch.LongTensor:
        return window_positions(self.prefix_pad, past, r)

    def mask(self, past: int, r: int) -> torch.BoolTensor:
        return window_mask(self.prefix_pad, past, r)

    def run(self, sequence: torch.LongTensor, r: int, past: int) -> torch.Tensor:
        towers = self.model.paligemma_with_expert
        embeddings = towers.embed_language_tokens(sequence[:, -r:]).to(self.dtype)
        (hidden, _), self.cache = towers.forward(
            attention_mask=prepare_attention_masks_4d(self.mask(past, r), dtype=self.dtype),
            position_ids=self.positions(past, r),
            past_key_values=self.cache,
            inputs_embeds=[embeddings, None],
            use_cache=True,
            adarms_cond=[None, None],
        )
        return towers.paligemma.lm_head(hidden)

    def keep(self, past: int, fed: int, kept: int) -> None:
        self.cache = rollback(self.cache, past + fed, past + kept)


@dataclass
class Prefill:
    """What pi0_fast's prefill leaves: the first token's logits, the cache, the prefix pad mask and ids."""

    logits: torch.Tensor
    cache: Any
    pad_masks: torch.Tensor
    prompt_ids: torch.LongTensor
    dtype: torch.dtype


def language_dtype(model: PI0FastPytorch) -> torch.dtype:
    """bfloat16 when pi0_fast runs its language model in bfloat16 (its ``dtype`` option), else float32."""
    layer = model.paligemma_with_expert.paligemma.model.language_model.layers[0]
    return torch.bfloat16 if layer.self_attn.q_proj.weight.dtype == torch.bfloat16 else torch.float32


def prefill(
    model: PI0FastPytorch, images: list, img_masks: list, tokens: torch.LongTensor, masks: torch.Tensor
) -> Prefill:
    """Run [images, prompt, BOS] once, with pi0_fast's own embedding, masks and positions."""
    batch = tokens.shape[0]
    bos = torch.full((batch, 1), model._paligemma_tokenizer.bos_token_id, dtype=torch.long, device=tokens.device)
    prompt_ids = torch.cat([tokens.long(), bos], dim=1)
    prompt_masks = torch.cat([masks.bool(), torch.ones_like(bos, dtype=torch.bool)], dim=1)
    embeddings, pad_masks, att_masks, _, _ = model.embed_prefix_fast(images, img_masks, prompt_ids, prompt_masks)
    dtype = language_dtype(model)
    embeddings = embeddings.to(dtype) if dtype == torch.bfloat16 else embeddings
    (hidden, _), cache = model.paligemma_with_expert.forward(
        attention_mask=prepare_attention_masks_4d(att_masks, dtype=embeddings.dtype),
        position_ids=torch.cumsum(pad_masks, dim=1) - 1,
        past_key_values=None,
        inputs_embeds=[embeddings, None],
        use_cache=True,
        adarms_cond=[None, None],
    )
    logits = model.paligemma_with_expert.paligemma.lm_head(hidden[:, -1])
    return Prefill(logits, cache, pad_masks, prompt_ids, embeddings.dtype)


class JacobiSampleActions:
    """A drop-in for ``PI0FastPytorch.sample_actions_fast_kv_cache`` (same arguments, same tokens), by Jacobi."""

    def __init__(self, model: PI0FastPytorch, options: JacobiOptions, blocks: type[Pi0FastBlocks] = Pi0FastBlocks):
        self.model = model
        self.options = options
        self.blocks = blocks

    @torch.no_grad()
    def __call__(
        self,
        images: list,
        img_masks: list,
        tokens: torch.LongTensor,
        masks: torch.Tensor,
        max_decoding_steps: int | None = None,
        temperature: float = 0.0,
    ) -> torch.LongTensor:
        if temperature and temperature > 0:
            raise ValueError(
                f"Jacobi decoding reproduces pi0_fast's greedy loop; temperature={temperature} samples. "
                "Set temperature=0 or enable_jacobi(policy, decoding='autoregressive')."
            )
        steps = self.model.config.max_action_tokens if max_decoding_steps is None else int(max_decoding_steps)
        start = prefill(self.model, images, img_masks, tokens, masks)
        tokenizer = self.model._paligemma_tokenizer
        result, stats = decode_action_tokens(
            self.blocks(self.model, start.cache, start.pad_masks, start.dtype),
            start.logits,
            start.prompt_ids,
            past=cache_length(start.cache),
            max_new_tokens=steps,
            end_token_id=tokenizer.convert_tokens_to_ids(END_OF_ACTION),
            options=self.options,
            pad_token_id=tokenizer.pad_token_id,
            cache=start.cache,
        )
        remember(self.model, stats)
        return result


def action_token_ids(policy: PI0FastPolicy) -> torch.LongTensor | None:
    """The PaliGemma ids of the FAST action tokens (pi0_fast maps action token a to vocab - 1 - skip - a)."""
    bpe = getattr(policy.action_tokenizer, "bpe_tokenizer", None)
    if bpe is None:
        return None
    top = policy._paligemma_tokenizer.vocab_size - 1 - policy.config.fast_skip_tokens
    return top - torch.arange(len(bpe))


def _check_policy(policy: Any) -> PI0FastPolicy:
    if not isinstance(policy, PI0FastPolicy):
        raise TypeError(
            f"enable_jacobi decodes FAST action tokens of a LeRobot pi0_fast policy (PI0FastPolicy); got "
            f"{type(policy).__name__}, which does not decode tokens this way"
        )
    if policy.config.temperature and policy.config.temperature > 0:
        raise ValueError(
            f"this pi0_fast samples (config.temperature={policy.config.temperature}); Jacobi decoding reproduces "
            "its greedy loop only. Set policy.config.temperature = 0.0 first."
        )
    if not policy.config.use_kv_cache:
        raise ValueError(
            "Jacobi decoding replaces pi0_fast's KV-cache loop; this policy has config.use_kv_cache=False. "
            "Set policy.config.use_kv_cache = True (same tokens) first."
        )
    return policy


def enable_jacobi(
    policy: PI0FastPolicy,
    decoding: str = "jacobi",
    horizon: int | None = None,
    init: InitSpec = "random",
    init_token_ids: Sequence[int] | torch.Tensor | None = None,
    seed: int | None = None,
) -> PI0FastPolicy:
    """Decode ``policy``'s action tokens by Jacobi iteration (``decoding="autoregressive"``: its own loop again).

    horizon: Jacobi block size (default: the whole ``max_decoding_steps`` budget in one block). init:
    the first guesses, as in ``generate(decoding="jacobi")``; random guesses are drawn from the FAST
    action tokens unless ``init_token_ids`` says otherwise. None of them changes the actions.
    """
    _check_policy(policy)
    model = policy.model
    if check_decoding(decoding) == "autoregressive":
        model.__dict__.pop(PATCHED, None)
        return policy
    check_horizon(horizon, policy.config.max_decoding_steps)
    if init_token_ids is None and (init is None or (isinstance(init, str) and init == "random")):
        init_token_ids = action_token_ids(policy)
    options = JacobiOptions(horizon=horizon, init=init, init_token_ids=init_token_ids, seed=seed)
    vocab_size = model.paligemma_with_expert.paligemma.lm_head.out_features
    options.guess(vocab_size, types.SimpleNamespace(pad_token_id=policy._paligemma_tokenizer.pad_token_id))
    setattr(model, PATCHED, JacobiSampleActions(model, options))
    return policy


def is_jacobi_enabled(policy: PI0FastPolicy) -> bool:
    return isinstance(policy.model.__dict__.get(PATCHED), JacobiSampleActions)


def sampler_inputs(policy: PI0FastPolicy, batch: dict[str, torch.Tensor]) -> tuple:
    """The positional arguments ``predict_action_chunk`` hands the token loop for a preprocessed ``batch``."""
    images, image_masks = policy._preprocess_images(batch)
    return images, image_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]


ENV_VAR = "PDVLA_PI0_FAST"


def parse_environment(value: str) -> dict[str, Any]:
    """``"jacobi"`` or ``"jacobi:horizon=16,init=pad"`` as ``enable_jacobi`` keywords."""
    decoding, _, rest = value.partition(":")
    options: dict[str, Any] = {"decoding": decoding.strip()}
    for item in (p for p in rest.split(",") if p.strip()):
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or key not in ("horizon", "init", "seed"):
            raise ValueError(f"{ENV_VAR}={value!r}: options are horizon=N, init=NAME, seed=N (got {item!r})")
        options[key] = raw.strip() if key == "init" else int(raw)
    check_decoding(options["decoding"])
    return options


def enable_from_environment(environ: dict[str, str] | None = None) -> bool:
    """Turn Jacobi on for every PI0FastPolicy built from now on when ``$PDVLA_PI0_FAST`` asks for it.

    LeRobot's scripts build their policy internally (``lerobot-eval --policy.path=...``) but import
    every installed ``lerobot_policy_*`` plugin first; ours calls this, so
    ``PDVLA_PI0_FAST=jacobi:horizon=16 lerobot-eval --policy.path=<pi0_fast> ...`` decodes with Jacobi.
    """
    value = (os.environ if environ is None else environ).get(ENV_VAR, "").strip()
    if not value or getattr(PI0FastPolicy.__init__, "_pdvla_options", None) == value:
        return bool(value)
    options = parse_environment(value)
    original = getattr(PI0FastPolicy.__init__, "_pdvla_original", PI0FastPolicy.__init__)

    def init(self: PI0FastPolicy, *args: Any, **kwargs: Any) -> None:
        original(self, *args, **kwargs)
        enable_jacobi(self, **options)

    init._pdvla_original = original  # type: ignore[attr-defined]
    init._pdvla_options = value  # type: ignore[attr-defined]
    PI0FastPolicy.__init__ = init
    return True


def disable_from_environment() -> None:
    """Undo :func:`enable_from_environment` (policies built later use pi0_fast's own loop)."""
    original = getattr(PI0FastPolicy.__init__, "_pdvla_original", None)
    if original is not None:
        PI0FastPolicy.__init__ = original
