"""A learned one-shot guess for a whole block: Jacobi's initial guess read off the prefill.

Jacobi iteration reaches the greedy output from any guess, so a guess head can never change what
is decoded; it only has to be right on most tokens for the block to converge in a few passes. The
head reads what the prefill already computed, the hidden state that the LM head turns into the
first token's logits, and predicts every position of the chunk at once over a small set of
candidate ids (a VLA's action bins and its end token). The base model stays frozen and unchanged;
the head is a separate file beside it (``guess_head.safetensors`` + ``guess_head.json``).

Three shapes, measured against each other by ``pdvla sim train-guess``: ``linear`` (one classifier
per position), ``mlp`` (a shared hidden layer, then one classifier per position) and ``decoder`` (a
tiny non-causal transformer whose position queries attend to the hidden state and to each other).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load as load_tensors
from safetensors.torch import save as save_tensors
from torch import nn

from .guesses import InitialGuess, WarmStartGuess
from .io import atomic_write_bytes, atomic_write_json

__all__ = ["GuessHead", "GuessHeadConfig", "HeadWithWarmStart", "GuessHeadError", "KINDS", "model_fingerprint"]

WEIGHTS_NAME = "guess_head.safetensors"
CONFIG_NAME = "guess_head.json"
KINDS = ("linear", "mlp", "decoder")
FORMAT_VERSION = 1


class GuessHeadError(ValueError):
    """A guess head file that cannot be used: missing, corrupt, or made for another model."""


@dataclass
class GuessHeadConfig:
    """What the head reads (``hidden_size``), predicts (``length`` positions over ``token_ids``) and its shape."""

    hidden_size: int
    length: int
    token_ids: list[int]
    kind: str = "mlp"
    width: int = 512
    layers: int = 2
    heads: int = 4
    dropout: float = 0.1
    first_token: bool = False  # also read the first generated token, which the prefill gives exactly
    base_model: str | None = None  # model_fingerprint of the model whose greedy chunks it learnt
    training: dict[str, Any] = field(default_factory=dict)  # how it was trained (steps, accuracy, seconds)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise GuessHeadError(f"guess head kind must be one of {KINDS}, got {self.kind!r}")
        if self.hidden_size < 1 or self.length < 1 or not self.token_ids:
            raise GuessHeadError(
                f"a guess head needs hidden_size >= 1, length >= 1 and token ids, got {self.hidden_size}, "
                f"{self.length} and {len(self.token_ids)} ids"
            )
        if self.kind == "decoder" and self.width % self.heads:
            raise GuessHeadError(f"decoder width {self.width} must be a multiple of heads {self.heads}")
        self.token_ids = [int(t) for t in self.token_ids]

    def to_dict(self) -> dict[str, Any]:
        return {"format_version": FORMAT_VERSION, **dataclasses.asdict(self)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GuessHeadConfig:
        version = data.get("format_version")
        if version != FORMAT_VERSION:
            raise GuessHeadError(f"guess head format_version {version!r}; this release reads {FORMAT_VERSION}")
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names - {"format_version", "weights_sha256"})
        if unknown:
            raise GuessHeadError(f"unknown guess head config fields {unknown}")
        return cls(**{k: v for k, v in data.items() if k in names})


def model_fingerprint(model: nn.Module) -> str:
    """A short hash of the LM head's weights: which base model a head was trained on."""
    weight = model.get_output_embeddings().weight.detach().float().cpu().contiguous()
    return hashlib.sha256(weight.numpy().tobytes()).hexdigest()[:16]


class _Decoder(nn.Module):
    """Position queries and the projected hidden state, one non-causal transformer over both."""

    def __init__(self, config: GuessHeadConfig) -> None:
        super().__init__()
        self.project = nn.Linear(config.hidden_size, config.width)
        self.queries = nn.Parameter(torch.randn(config.length, config.width) * 0.02)
        layer = nn.TransformerEncoderLayer(
            config.width, config.heads, 2 * config.width, config.dropout, batch_first=True, norm_first=True
        )
        self.blocks = nn.TransformerEncoder(layer, config.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(config.width)

    def forward(self, hidden: torch.Tensor) -> torch.Tensor:
        memory = self.project(hidden)[:, None]
        tokens = torch.cat([memory, self.queries[None] + memory], dim=1)
        return self.norm(self.blocks(tokens)[:, 1:])


class GuessHead(nn.Module):
    """Predicts the ``length`` generated tokens of a block from the prefill's last hidden state."""

    def __init__(self, config: GuessHeadConfig) -> None:
        super().__init__()
        self.config = config
        length, classes = config.length, len(config.token_ids)
        self.register_buffer("token_ids", torch.tensor(config.token_ids, dtype=torch.long), persistent=False)
        if config.first_token:  # one more class for a first token outside the candidates; starts as a no-op
            self.first = nn.Embedding(classes + 1, config.hidden_size)
            nn.init.zeros_(self.first.weight)
        if config.kind == "linear":
            self.body: nn.Module = nn.LayerNorm(config.hidden_size)
            self.out = nn.Linear(config.hidden_size, length * classes)
        elif config.kind == "mlp":
            self.body = nn.Sequential(
                nn.LayerNorm(config.hidden_size),
                nn.Linear(config.hidden_size, config.width),
                nn.GELU(),
                nn.Dropout(config.dropout),
            )
            self.out = nn.Linear(config.width, length * classes)
        else:
            self.body = _Decoder(config)
            self.out = nn.Linear(config.width, classes)

    def forward(self, hidden: torch.Tensor, first: torch.LongTensor | None = None) -> torch.Tensor:
        """Logits ``[batch, length, len(token_ids)]`` for hidden states ``[batch, hidden_size]``.

        ``first``: the first generated token ids ``[batch]``, which a ``first_token`` head also reads.
        """
        if hidden.dim() != 2 or hidden.shape[1] != self.config.hidden_size:
            raise GuessHeadError(
                f"the guess head reads hidden states [batch, {self.config.hidden_size}], got {tuple(hidden.shape)}: "
                "it was trained on a model with another hidden size"
            )
        weight = self.out.weight
        hidden = hidden.to(device=weight.device, dtype=weight.dtype)
        if self.config.first_token:
            if first is None:
                raise GuessHeadError("this guess head reads the first generated token too: pass first=")
            hidden = hidden + self.first(self.classes(first.to(weight.device)))
        logits = self.out(self.body(hidden))
        return logits.view(hidden.shape[0], self.config.length, len(self.config.token_ids))

    def classes(self, tokens: torch.LongTensor) -> torch.LongTensor:
        """Candidate indices of token ids; an id that is not a candidate maps to ``len(token_ids)``."""
        match = tokens.long()[..., None] == self.token_ids
        return torch.where(match.any(-1), match.long().argmax(-1), len(self.config.token_ids))

    @torch.no_grad()
    def predict(self, hidden: torch.Tensor, first: torch.LongTensor | None = None) -> torch.LongTensor:
        """Token ids ``[batch, length]``: the most likely candidate at every position."""
        was_training = self.training
        self.eval()
        ids = self.token_ids[self.forward(hidden, first).argmax(-1)]
        self.train(was_training)
        return ids

    def from_prefill(self, hidden: torch.Tensor) -> InitialGuess:
        """The ``guesses.PrefillGuess`` interface: Jacobi's guess per generated position."""
        if self.config.first_token:
            return HeadWithWarmStart(self, None, 0).from_prefill(hidden)
        return WarmStartGuess(self.predict(hidden).to(hidden.device))

    def with_warm_start(self, tokens: torch.LongTensor | None, overlap: int) -> HeadWithWarmStart:
        """The head's guess, with the first ``overlap`` positions taken from ``tokens`` (a shifted previous chunk)."""
        return HeadWithWarmStart(self, tokens, overlap)

    # ---------------------------------------------------------------- files

    def check_model(self, model: nn.Module) -> None:
        """Raise if the head cannot read this model's hidden states or guesses ids outside its vocabulary."""
        head = model.get_output_embeddings()
        if head is None:
            raise GuessHeadError(f"{type(model).__name__} has no LM head, which the guess head reads")
        hidden, vocab = head.weight.shape[1], head.weight.shape[0]
        if hidden != self.config.hidden_size:
            raise GuessHeadError(
                f"the guess head reads {self.config.hidden_size}-wide hidden states but this model's are {hidden}: "
                "it was trained for another model; train one for this model (pdvla sim train-guess)"
            )
        bad = [t for t in self.config.token_ids if not 0 <= t < vocab]
        if bad:
            raise GuessHeadError(f"the guess head predicts ids outside this model's vocabulary of {vocab}: {bad[:5]}")

    def matches(self, model: nn.Module) -> bool:
        """Whether the head was trained on exactly this model's weights (a stale head is still exact, only slower)."""
        return self.config.base_model is None or self.config.base_model == model_fingerprint(model)

    def save(self, folder: str | os.PathLike[str]) -> Path:
        """``guess_head.safetensors`` then ``guess_head.json`` (with the weights' hash), each written atomically."""
        folder = Path(folder)
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        data = save_tensors(state, metadata={"format": "pt"})
        atomic_write_bytes(folder / WEIGHTS_NAME, data)
        config = {**self.config.to_dict(), "weights_sha256": hashlib.sha256(data).hexdigest()}
        atomic_write_json(folder / CONFIG_NAME, config)
        return folder / CONFIG_NAME

    @staticmethod
    def exists(folder: str | os.PathLike[str]) -> bool:
        return (Path(folder) / CONFIG_NAME).exists() or (Path(folder) / WEIGHTS_NAME).exists()

    @classmethod
    def load(cls, folder: str | os.PathLike[str], device: str | torch.device | None = None) -> GuessHead:
        """A head saved by :meth:`save`; a missing, corrupt or mismatched pair of files raises ``GuessHeadError``."""
        folder = Path(folder)
        config_path, weights_path = folder / CONFIG_NAME, folder / WEIGHTS_NAME
        for path in (config_path, weights_path):
            if not path.exists():
                raise GuessHeadError(f"{path} is missing: a guess head is {CONFIG_NAME} + {WEIGHTS_NAME}")
        try:
            data = json.loads(config_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise GuessHeadError(f"{config_path} is not valid JSON ({err}): retrain or restore the head") from err
        if not isinstance(data, dict):
            raise GuessHeadError(f"{config_path} must hold a JSON object, got {type(data).__name__}")
        try:
            config = GuessHeadConfig.from_dict(data)
        except TypeError as err:
            raise GuessHeadError(f"{config_path}: {err}") from err
        raw = weights_path.read_bytes()
        expected = data.get("weights_sha256")
        if expected is not None and hashlib.sha256(raw).hexdigest() != expected:
            raise GuessHeadError(
                f"{weights_path} does not match {config_path} (sha256 differs): the pair comes from two saves "
                "or the weights are damaged; retrain or restore the head"
            )
        try:
            state = load_tensors(raw)
        except SafetensorError as err:
            raise GuessHeadError(f"{weights_path} is not a safetensors file ({err})") from err
        head = cls(config)
        try:
            head.load_state_dict(state)
        except RuntimeError as err:
            raise GuessHeadError(f"{weights_path} does not fit {config_path}: {err}") from err
        head.eval()
        return head.to(device) if device is not None else head


class HeadWithWarmStart:
    """A ``guesses.PrefillGuess``: the previous chunk for the overlap, the head for the new steps.

    ``tokens[:, j]`` guesses generated token ``j`` for ``j < overlap`` (the previous chunk shifted by the
    executed steps, as ``WarmStartGuess``); later positions are the head's. ``tokens=None``: the head alone.
    """

    def __init__(self, head: GuessHead, tokens: torch.LongTensor | None, overlap: int) -> None:
        if overlap < 0:
            raise ValueError(f"overlap must be >= 0, got {overlap}")
        self.head, self.tokens, self.overlap = head, tokens, overlap

    def from_prefill(self, hidden: torch.Tensor) -> InitialGuess:
        return _HeadGuess(self, hidden)

    def guesses(self, hidden: torch.Tensor, first: torch.LongTensor | None) -> torch.LongTensor:
        guesses = self.head.predict(hidden, first).to(hidden.device)
        if self.tokens is not None and self.overlap:
            tokens = self.tokens.to(hidden.device).long()
            width = min(self.overlap, tokens.shape[-1], guesses.shape[1])
            guesses[:, :width] = tokens[..., :width]
        return guesses


class _HeadGuess:
    """The head's guesses, made when the first block is guessed: by then the prefill's token is committed,
    which a ``first_token`` head reads (``sequence[:, prompt_length]``)."""

    def __init__(self, source: HeadWithWarmStart, hidden: torch.Tensor) -> None:
        self.source, self.hidden = source, hidden
        self.made: WarmStartGuess | None = None

    def __call__(self, sequence: torch.LongTensor, prompt_length: int, n: int) -> torch.LongTensor:
        if self.made is None:
            wants = self.source.head.config.first_token and sequence.shape[1] > prompt_length
            first = sequence[:, prompt_length] if wants else None
            self.made = WarmStartGuess(self.source.guesses(self.hidden, first))
        return self.made(sequence, prompt_length, n)
