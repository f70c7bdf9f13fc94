"""A small LLaVA-style VLA with PD-VLA decoding: config, tokenizer, processor, model/policy, training."""

from .configuration_vla import DEFAULT_PROMPT_TEMPLATE, VLAConfig
from .modeling_vla import ActionGrammar, VLAPolicy, build_small_vla, shifted_chunk, warm_start_ids
from .processor_vla import VLAProcessor, discretize_state, format_state, to_pixel_values
from .tokenizer_vla import SPECIAL_TOKENS, VLATokenIds, build_vla_tokenizer, token_ids

__all__ = [
    "DEFAULT_PROMPT_TEMPLATE",
    "SPECIAL_TOKENS",
    "ActionGrammar",
    "VLAConfig",
    "VLAPolicy",
    "VLAProcessor",
    "VLATokenIds",
    "build_small_vla",
    "build_vla_tokenizer",
    "discretize_state",
    "format_state",
    "to_pixel_values",
    "token_ids",
    "shifted_chunk",
    "warm_start_ids",
]
