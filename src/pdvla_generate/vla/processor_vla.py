"""Observations to model inputs: the PD-VLA prompt and pixel values.

Following the paper, the instruction and the proprioception are concatenated into one text
(the state discretised into numbers, like pi0-FAST's ``State: ...``), each camera image (static,
gripper) contributes one run of image placeholders -- as many as the vision tower produces
features -- and the begin-of-action token ends the prompt, so generation yields exactly
``m * D`` action tokens and the end-of-action token. Batches are left padded for generation and
right padded for training (where the default position ids then stay correct).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Union

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import ArrayLike, NDArray
from transformers import PreTrainedTokenizerFast

from ..actions import ActionNormalizer
from .configuration_vla import VLAConfig
from .tokenizer_vla import SPECIAL_TOKENS, VLATokenIds, token_ids

__all__ = [
    "Images",
    "VLAProcessor",
    "discretize_state",
    "format_state",
    "pad_sequences",
    "render_prompt",
    "to_pixel_values",
]

Image = Union[np.ndarray, torch.Tensor]
Images = Union[Image, Sequence[Image], Mapping[str, Image]]


def discretize_state(normalized: ArrayLike, bins: int) -> NDArray[np.int64]:
    """Bin index per dimension for a state normalised to [-1, 1] (values outside are clipped)."""
    x = np.asarray(normalized, dtype=np.float64)
    if not np.isfinite(x).all():
        raise ValueError(f"state must be finite, got {x.tolist()}")
    index = np.floor((np.clip(x, -1.0, 1.0) + 1.0) / 2.0 * bins).astype(np.int64)
    return np.minimum(index, bins - 1)


def format_state(bins: ArrayLike) -> str:
    """State bins as the prompt writes them: space-separated numbers."""
    return " ".join(str(int(b)) for b in np.asarray(bins).reshape(-1))


def render_prompt(template: str, instruction: str, state_text: str, image_text: str) -> str:
    """Fill the template; plain ``str.replace`` so braces inside an instruction are harmless."""
    filled = template.replace("{state}", state_text).replace("{images}", image_text)
    return filled.replace("{instruction}", instruction.strip())


def to_pixel_values(image: Any, size: int, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """One image as a normalised float32 tensor ``[3, size, size]``.

    numpy arrays (and anything ``np.asarray`` accepts, e.g. PIL images) are ``H x W x C`` as cameras
    deliver them; torch tensors are ``C x H x W`` as LeRobot and torchvision use them. uint8 values
    are 0..255, float values 0..1. Grayscale (one channel or 2-D) is repeated to RGB.
    """
    if isinstance(image, torch.Tensor):
        x = image.detach().cpu()
        x = x.unsqueeze(0) if x.dim() == 2 else x
    else:
        arr = np.asarray(image)
        arr = arr[..., None] if arr.ndim == 2 else arr
        if arr.ndim != 3:
            raise ValueError(f"a numpy image must be H x W x C, got shape {arr.shape}")
        x = torch.from_numpy(np.ascontiguousarray(arr)).permute(2, 0, 1)
    if x.dim() != 3 or x.shape[0] not in (1, 3):
        raise ValueError(f"an image needs 1 or 3 channels (tensor C x H x W, array H x W x C), got {tuple(x.shape)}")
    x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    if not torch.isfinite(x).all():
        raise ValueError("image contains NaN or inf")
    x = x.expand(3, -1, -1) if x.shape[0] == 1 else x
    if tuple(x.shape[1:]) != (size, size):
        x = F.interpolate(x[None], size=(size, size), mode="bilinear", align_corners=False, antialias=True)[0]
    m = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)
    return ((x - m) / s).contiguous()


def pad_sequences(
    seqs: Sequence[Sequence[int]], pad_value: int, side: str = "left"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Stack ragged id lists into ``[B, L]`` ids and attention mask, padding on ``side``."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    if not seqs:
        raise ValueError("cannot pad an empty batch")
    width = max(len(s) for s in seqs)
    ids = torch.full((len(seqs), width), pad_value, dtype=torch.long)
    mask = torch.zeros((len(seqs), width), dtype=torch.long)
    for row, seq in enumerate(seqs):
        cols = slice(width - len(seq), width) if side == "left" else slice(0, len(seq))
        ids[row, cols] = torch.as_tensor(list(seq), dtype=torch.long)
        mask[row, cols] = 1
    return ids, mask


class VLAProcessor:
    """Build prompts and pixel values for a VLA policy (tokenizer + config + state statistics)."""

    def __init__(
        self, tokenizer: PreTrainedTokenizerFast, config: VLAConfig, state_normalizer: ActionNormalizer | None = None
    ) -> None:
        if state_normalizer is not None and state_normalizer.action_dim != config.state_dim:
            raise ValueError(
                f"state normalizer has {state_normalizer.action_dim} dims, config.state_dim={config.state_dim}"
            )
        self.tokenizer = tokenizer
        self.config = config
        self.state_normalizer = state_normalizer
        self.ids: VLATokenIds = token_ids(tokenizer)
        self.image_text = " ".join([SPECIAL_TOKENS["image"] * config.image_tokens_per_image] * config.num_images)

    def state_text(self, state: ArrayLike | None) -> str:
        """The discretised proprioception as it appears in the prompt ("" without a state)."""
        if self.config.state_dim == 0:
            if state is not None and np.asarray(state).size:
                raise ValueError("config.state_dim is 0 but a state was given")
            return ""
        if state is None:
            raise ValueError(f"this policy needs a state of {self.config.state_dim} values")
        x = np.asarray(state, dtype=np.float64).reshape(-1)
        if x.shape != (self.config.state_dim,):
            raise ValueError(f"state must have {self.config.state_dim} values, got shape {np.shape(state)}")
        normalized = self.state_normalizer.normalize(x) if self.state_normalizer is not None else x
        return format_state(discretize_state(normalized, self.config.state_bins))

    def prompt_text(self, instruction: str, state: ArrayLike | None) -> str:
        return render_prompt(self.config.prompt_template, instruction, self.state_text(state), self.image_text)

    def prompt_ids(self, instruction: str, state: ArrayLike | None) -> list[int]:
        """``<bos>`` + tokenized prompt (with image placeholders) + begin-of-action."""
        body = self.tokenizer(self.prompt_text(instruction, state), add_special_tokens=False)["input_ids"]
        n_image = sum(1 for t in body if t == self.ids.image)
        expected = self.config.num_images * self.config.image_tokens_per_image
        if n_image != expected:
            raise ValueError(
                f"prompt has {n_image} image tokens, expected {expected}: does the instruction hold <image>?"
            )
        return [self.ids.bos, *body, self.ids.begin_action]

    def camera_images(self, images: Images) -> list[Image]:
        """The observation's images in camera order: a mapping by camera name, a sequence, or one image."""
        names = self.config.camera_names
        if isinstance(images, Mapping):
            missing = [n for n in names if n not in images]
            if missing:
                raise ValueError(f"missing camera image(s) {missing}; expected keys {list(names)}")
            return [images[n] for n in names]
        if _is_single_image(images):
            found = [images]
        elif isinstance(images, (np.ndarray, torch.Tensor)) and images.ndim == 4:
            found = list(images)
        else:
            found = list(images)  # type: ignore[arg-type]
        if len(found) != len(names):
            raise ValueError(f"expected {len(names)} image(s) ({', '.join(names)}), got {len(found)}")
        return found

    def pixel_values(self, images: Images) -> torch.Tensor:
        """``[num_images, 3, S, S]`` for one observation."""
        cfg = self.config
        return torch.stack(
            [to_pixel_values(im, cfg.image_size, cfg.image_mean, cfg.image_std) for im in self.camera_images(images)]
        )

    def __call__(
        self,
        images: Sequence[Images],
        instructions: Sequence[str] | str,
        states: ArrayLike | Sequence[ArrayLike | None] | None = None,
        suffixes: Sequence[Sequence[int]] | None = None,
        padding_side: str = "left",
    ) -> dict[str, torch.Tensor]:
        """A batch: ``input_ids``, ``attention_mask``, ``pixel_values`` ``[B * num_images, 3, S, S]``.

        ``suffixes`` (e.g. action tokens + end token for training) are appended after each prompt;
        ``prompt_lengths`` gives each row's prompt length including the begin-of-action token.
        """
        n = len(images)
        instructions = [instructions] * n if isinstance(instructions, str) else list(instructions)
        state_rows = [None] * n if states is None else list(states)  # type: ignore[arg-type]
        if not (len(instructions) == len(state_rows) == n) or (suffixes is not None and len(suffixes) != n):
            raise ValueError(
                f"batch parts differ in length: {n} images, {len(instructions)} instructions, {len(state_rows)} states"
            )
        prompts = [self.prompt_ids(text, state) for text, state in zip(instructions, state_rows, strict=True)]
        rows = (
            prompts if suffixes is None else [p + [int(t) for t in s] for p, s in zip(prompts, suffixes, strict=True)]
        )
        input_ids, attention_mask = pad_sequences(rows, self.ids.pad, padding_side)
        pixel_values = torch.cat([self.pixel_values(im) for im in images])
        lengths = torch.tensor([len(p) for p in prompts], dtype=torch.long)
        return {
            "input_ids": input_ids,
            "attention_mask": attention_mask,
            "pixel_values": pixel_values,
            "prompt_lengths": lengths,
        }


def _is_single_image(images: Any) -> bool:
    if isinstance(images, torch.Tensor):
        return images.dim() in (2, 3)
    if isinstance(images, np.ndarray):
        return images.ndim in (2, 3)
    return not isinstance(images, (list, tuple))
