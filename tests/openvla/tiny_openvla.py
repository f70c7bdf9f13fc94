"""A tiny model of OpenVLA's shape, written for these tests (no OpenVLA code).

What matters about OpenVLA's ``OpenVLAForActionPrediction`` for Jacobi decoding, reproduced here:

* the prompt forward inserts image patch embeddings after BOS, so the cache holds
  ``n_patches + len(input_ids)`` positions while ``input_ids`` holds only the text;
* its forward takes a KV cache only with one new token (batch 1, no mask, no position ids);
  a multi-token input on a warm cache is refused;
* ``language_model`` is a real ``LlamaForCausalLM``;
* ``predict_action`` appends the empty token 29871 (without extending a given attention mask),
  calls ``self.generate(input_ids, max_new_tokens=action_dim, **kwargs)`` and maps the last
  ``action_dim`` ids to bin centres (``bins = linspace(-1, 1, 256)``, bin ``vocab_size - id - 1``
  clipped to [0, 254]) unnormalised with the dataset's q01/q99.

Unlike OpenVLA's class it tolerates the empty cache that generate passes to the prompt forward
on transformers >= 4.57, so that the greedy reference also runs there. Weights are sharpened
(query/key projections and LM head scaled up) so a wrong position id or a stale cache entry
changes the greedy output; the LM-head rows of non-action ids are zeroed, so greedy decoding emits
action tokens (as a trained OpenVLA does) and the decoded actions differ when the tokens do.
"""

from __future__ import annotations

import inspect
from typing import Any

import numpy as np
import torch
from torch import nn
from transformers import GenerationMixin, LlamaConfig, LlamaForCausalLM, PreTrainedModel

EMPTY_TOKEN = 29871
VOCAB_SIZE = 32064  # Llama-2's 32000 padded to a multiple of 64, as in OpenVLA
PAD_TO_MULTIPLE_OF = 64
N_ACTION_BINS = 256
NORM_STATS = {
    "bridge": {
        "action": {
            "q01": [-0.03, -0.04, -0.02, -0.1, -0.1, -0.2, 0.0],
            "q99": [0.03, 0.04, 0.05, 0.1, 0.1, 0.2, 1.0],
            "mask": [True, True, True, True, True, True, False],
        }
    },
    "short": {"action": {"q01": [-1.0, -1.0, 0.0], "q99": [1.0, 1.0, 1.0]}},
}


def cache_length(cache: Any) -> int:
    if cache is None:
        return 0
    if isinstance(cache, tuple):
        return int(cache[0][0].shape[-2]) if cache else 0
    return int(cache.get_seq_length())


class TinyOpenVLA(PreTrainedModel, GenerationMixin):
    config_class = LlamaConfig
    main_input_name = "input_ids"

    def __init__(self, config: LlamaConfig, image_size: int = 12, patch_size: int = 4) -> None:
        super().__init__(config)
        vision_dim = 24
        self.patch_embed = nn.Conv2d(3, vision_dim, patch_size, stride=patch_size)
        self.projector = nn.Sequential(
            nn.Linear(vision_dim, config.hidden_size), nn.GELU(), nn.Linear(config.hidden_size, config.hidden_size)
        )
        self.language_model = LlamaForCausalLM(config)
        self.n_patches = (image_size // patch_size) ** 2
        self.norm_stats = NORM_STATS
        self.vocab_size = config.vocab_size - PAD_TO_MULTIPLE_OF
        bins = np.linspace(-1, 1, N_ACTION_BINS)
        self.bin_centers = (bins[:-1] + bins[1:]) / 2.0
        self._lm_cache_key = (
            "cache" if "cache" in inspect.signature(type(self.language_model).forward).parameters else "past_key_values"
        )
        self.post_init()

    def get_input_embeddings(self) -> nn.Module:
        return self.language_model.get_input_embeddings()

    def get_output_embeddings(self) -> nn.Module:
        return self.language_model.get_output_embeddings()

    def _init_weights(self, module: nn.Module) -> None:
        """Keep torch's default init (this model is never trained or loaded)."""

    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        pixel_values: torch.FloatTensor | None = None,
        past_key_values: Any = None,
        use_cache: bool | None = None,
        output_attentions: bool | None = None,
        output_hidden_states: bool | None = None,
        return_dict: bool | None = None,
    ) -> Any:
        cache = {self._lm_cache_key: past_key_values}
        if cache_length(past_key_values) > 0:
            if input_ids.shape[1] != 1 or input_ids.shape[0] != 1:
                raise AssertionError("cached generation takes exactly one new token, batch size 1")
            return self.language_model(input_ids=input_ids, use_cache=use_cache, return_dict=True, **cache)
        if pixel_values is None:
            raise AssertionError("the prompt forward needs pixel_values")
        patches = self.projector(self.patch_embed(pixel_values.to(self.dtype)).flatten(2).transpose(1, 2))
        text = self.get_input_embeddings()(input_ids)
        embeds = torch.cat([text[:, :1], patches, text[:, 1:]], dim=1)
        if attention_mask is not None:
            ones = attention_mask.new_ones(attention_mask.shape[0], patches.shape[1])
            attention_mask = torch.cat([attention_mask[:, :1], ones, attention_mask[:, 1:]], dim=1)
        return self.language_model(
            inputs_embeds=embeds, attention_mask=attention_mask, use_cache=use_cache, return_dict=True
        )

    def prepare_inputs_for_generation(
        self,
        input_ids: torch.LongTensor,
        past_key_values: Any = None,
        attention_mask: torch.Tensor | None = None,
        pixel_values: torch.FloatTensor | None = None,
        **kwargs: Any,
    ) -> dict:
        if input_ids.shape[0] > 1:
            raise ValueError("Generation with batch size > 1 is not supported")
        cache = past_key_values if past_key_values is not None else kwargs.get("cache")
        if cache_length(cache) > 0:
            input_ids = input_ids[:, -1:]
        return {
            "input_ids": input_ids,
            "attention_mask": attention_mask,
            "pixel_values": pixel_values,
            "past_key_values": cache,
            "use_cache": kwargs.get("use_cache"),
        }

    def get_action_dim(self, unnorm_key: str) -> int:
        return len(self.norm_stats[unnorm_key]["action"]["q01"])

    def predict_action(self, input_ids: torch.LongTensor, unnorm_key: str, **kwargs: Any) -> np.ndarray:
        if not bool((input_ids[:, -1] == EMPTY_TOKEN).all()):
            input_ids = torch.cat([input_ids, input_ids.new_full((input_ids.shape[0], 1), EMPTY_TOKEN)], dim=1)
        dim = self.get_action_dim(unnorm_key)
        generated = self.generate(input_ids, max_new_tokens=dim, **kwargs)
        ids = generated[0, -dim:].cpu().numpy()
        normalized = self.bin_centers[np.clip(self.vocab_size - ids - 1, 0, len(self.bin_centers) - 1)]
        stats = self.norm_stats[unnorm_key]["action"]
        low, high = np.asarray(stats["q01"]), np.asarray(stats["q99"])
        mask = np.asarray(stats.get("mask", np.ones_like(low, dtype=bool)))
        return np.where(mask, 0.5 * (normalized + 1) * (high - low) + low, normalized)


@torch.no_grad()
def build(seed: int = 0, sharpness: float = 8.0, dtype: torch.dtype = torch.float32) -> TinyOpenVLA:
    torch.manual_seed(seed)
    config = LlamaConfig(
        vocab_size=VOCAB_SIZE,
        hidden_size=32,
        intermediate_size=64,
        num_hidden_layers=2,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=256,
        bos_token_id=1,
        eos_token_id=2,
        pad_token_id=32000,
        tie_word_embeddings=False,
    )
    model = TinyOpenVLA(config).to(dtype).eval()
    gain = sharpness**1.5
    for name, module in model.language_model.named_modules():
        if name.rsplit(".", 1)[-1] in ("q_proj", "k_proj"):
            module.weight.mul_(gain)
    model.language_model.lm_head.weight.mul_(gain)
    head = model.language_model.lm_head.weight
    head[: model.vocab_size - N_ACTION_BINS] = 0  # greedy emits action tokens (not the padding ids either)
    head[model.vocab_size :] = 0
    model.projector[-1].weight.mul_(20.0)  # the image must matter to the greedy output
    return model


def prompt(seed: int, length: int = 9) -> dict:
    """A BOS-led prompt ending in "Out:"-like text (without 29871, which predict_action appends) and an image."""
    g = torch.Generator().manual_seed(1000 + seed)
    ids = torch.randint(3, 29000, (1, length), generator=g)
    ids[0, 0] = 1
    return {"input_ids": ids, "pixel_values": torch.randn(1, 3, 12, 12, generator=g)}
