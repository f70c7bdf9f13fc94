"""Configuration of a small PD-VLA policy: chunk shape, prompt layout, discretisation and model sizes.

One JSON-serialisable dataclass travels with every saved policy, so a loaded policy builds the same
prompts, decodes the same chunk shape and tokenises actions and proprioception exactly as in training.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = ["DEFAULT_PROMPT_TEMPLATE", "NORMALIZER_MODES", "VLAConfig"]

# OpenVLA's prompt with pi0-FAST's discretised "State:" appended; ``{images}`` is replaced by one
# run of image placeholders per camera, and the begin-of-action token always follows the prompt.
DEFAULT_PROMPT_TEMPLATE = "In: what action should the robot take to {instruction} ? State: {state} ; {images} Out:"
NORMALIZER_MODES = ("q99", "mean_std")
TEXT_BACKBONES = ("llama", "qwen3_5")
_FORMAT = "pdvla_generate.VLAConfig"
_VERSION = 1


@dataclass
class VLAConfig:
    """Everything needed to rebuild a policy's prompt, chunk format and (untrained) model.

    chunk_size m and action_dim D give ``m * D`` action tokens per chunk (time-major), followed by
    the end-of-action token. ``n_bins`` uniform bins over ``[action_low, action_high]`` (normalised
    space) map onto the top ``n_bins`` token ids, as in OpenVLA. ``zero_bin`` decodes the bin that
    contains the *raw* action 0 to exactly 0.0 per dimension (environments that only hold position
    for an exact zero). The state (``state_dim`` values, normalised to [-1, 1]) is cut into
    ``state_bins`` bins and written as numbers in the prompt, like pi0-FAST. ``ordinal_embeddings``
    initialises the embeddings of those numbers and of the action bins (and the action rows of the
    LM head) with a smooth code of the bin's value, so neighbouring bins start out alike and a small
    model generalises across bins instead of learning each one from scratch. ``num_images`` cameras
    (the paper: static + gripper) are named by ``camera_names`` for dict inputs. ``vocab_size`` is
    filled in from the tokenizer when the policy is built. ``text_backbone`` picks the language model:
    Llama (attention only), or Qwen3.5's hybrid (gated delta-net linear attention in every other layer,
    full attention in the rest; transformers >= 5.27 decodes it exactly in parallel).
    """

    chunk_size: int = 5
    action_dim: int = 7
    n_bins: int = 256
    action_low: float = -1.0
    action_high: float = 1.0
    zero_bin: bool = False
    normalizer_mode: str = "q99"
    state_dim: int = 8
    state_bins: int = 256
    num_images: int = 2
    camera_names: tuple[str, ...] | None = None
    image_size: int = 32
    patch_size: int = 8
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)
    prompt_template: str = DEFAULT_PROMPT_TEMPLATE
    text_hidden_size: int = 128
    text_intermediate_size: int = 256
    text_layers: int = 4
    text_heads: int = 4
    text_kv_heads: int = 4
    text_backbone: str = "llama"
    vision_hidden_size: int = 64
    vision_intermediate_size: int = 128
    vision_layers: int = 2
    vision_heads: int = 4
    max_position_embeddings: int = 512
    initializer_range: float = 0.02
    ordinal_embeddings: bool = True
    seed: int = 0
    vocab_size: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.camera_names = _camera_names(self.num_images, self.camera_names)
        self.image_mean = tuple(float(x) for x in self.image_mean)  # type: ignore[assignment]
        self.image_std = tuple(float(x) for x in self.image_std)  # type: ignore[assignment]
        positive = ("chunk_size", "action_dim", "n_bins", "state_bins", "num_images", "image_size", "patch_size")
        for name in positive:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"VLAConfig.{name} must be a positive int, got {value!r}")
        if self.state_dim < 0:
            raise ValueError(f"VLAConfig.state_dim must be >= 0, got {self.state_dim}")
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} must be a multiple of patch_size {self.patch_size}")
        if self.text_backbone not in TEXT_BACKBONES:
            raise ValueError(f"text_backbone must be one of {TEXT_BACKBONES}, got {self.text_backbone!r}")
        if self.normalizer_mode not in NORMALIZER_MODES:
            raise ValueError(f"normalizer_mode must be one of {NORMALIZER_MODES}, got {self.normalizer_mode!r}")
        if not self.action_low < self.action_high:
            raise ValueError(f"action_low must be < action_high, got {self.action_low}, {self.action_high}")
        if len(self.image_mean) != 3 or len(self.image_std) != 3 or min(self.image_std) <= 0:
            raise ValueError("image_mean and image_std need 3 values each, std > 0")
        needed = ["{instruction}", "{images}"] + (["{state}"] if self.state_dim else [])
        missing = [f for f in needed if f not in self.prompt_template]
        if missing:
            raise ValueError(f"prompt_template lacks the field(s) {missing}: {self.prompt_template!r}")

    @property
    def image_tokens_per_image(self) -> int:
        """Placeholders per image: one per patch (LLaVA's "default" strategy drops CLIP's CLS token)."""
        return (self.image_size // self.patch_size) ** 2

    @property
    def n_action_tokens(self) -> int:
        return self.chunk_size * self.action_dim

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON types (tuples become lists); ``from_dict`` restores an equal config."""
        return {"format": _FORMAT, "version": _VERSION, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> VLAConfig:
        """Rebuild from ``to_dict``; unknown keys are an error (a silently dropped field changes behaviour)."""
        data = dict(data)
        fmt, version = data.pop("format", _FORMAT), data.pop("version", _VERSION)
        if fmt != _FORMAT or version != _VERSION:
            raise ValueError(f"not a VLAConfig v{_VERSION} dict (format={fmt!r}, version={version!r})")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown VLAConfig field(s) {unknown}; put free-form values under 'extra'")
        return cls(**data)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, allow_nan=False) + "\n"

    @classmethod
    def from_json(cls, text: str) -> VLAConfig:
        return cls.from_dict(json.loads(text))

    def replace(self, **changes: Any) -> VLAConfig:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def _camera_names(num_images: int, names: Any) -> tuple[str, ...]:
    """The paper's two cameras by default; any other count gets numbered names."""
    if names is None:
        return ("static", "gripper") if num_images == 2 else tuple(f"camera{i}" for i in range(num_images))
    names = tuple(str(n) for n in names)
    if len(names) != num_images or len(set(names)) != len(names):
        raise ValueError(f"camera_names must be {num_images} distinct names, got {list(names)}")
    return names
