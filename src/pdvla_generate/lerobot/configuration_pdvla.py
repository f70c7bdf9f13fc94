"""LeRobot configuration of the PD-VLA policy (``--policy.type=pdvla``).

The policy normalises and tokenises for itself (OpenVLA-style q01/q99 bins for actions, discretised
proprioception in the prompt), so the dataset statistics and task texts it was built from are stored
*in this config*: a checkpoint's ``config.json`` rebuilds exactly the same tokenizer and
normalisers, and ``model.safetensors`` holds the weights -- LeRobot's own two-file layout.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import NormalizationMode
from lerobot.optim.optimizers import AdamWConfig

from ..api import DECODINGS
from ..vla.configuration_vla import VLAConfig

__all__ = ["INITS", "REFINERS", "PDVLAConfig"]

INITS = ("random", "pad", "repeat", "warm_start", "warm_start_extrapolate", "head", "head_warm_start")
REFINERS = ("none", "ngram", "recycle")


@PreTrainedConfig.register_subclass("pdvla")
@dataclass
class PDVLAConfig(PreTrainedConfig):
    """Chunking, decoding and model size of a small LLaVA-style VLA decoded with PD-VLA.

    decoding: "jacobi" (parallel fixed-point decoding, same actions as greedy AR) or "autoregressive".
    horizon: Jacobi block size (None: the whole chunk, ``chunk_size * action_dim + 1`` tokens).
    horizon_auto: one block per chunk, each pass as wide as the measured pass cost and the learnt
    commit rate make cheapest per token, down to one token (``horizon="auto"``; for big batches, e.g.
    ``lerobot-eval --eval.batch_size=N``). per_row: in a batch, each env's chunk commits its own
    accepted prefix and leaves the forward when done (False: the batch commits what all agree on).
    init: Jacobi's initial guess: "random" action tokens (the paper), "pad", "repeat", or
    "warm_start" (the previous chunk's unexecuted actions, shifted, its last action held for the new
    steps; the first chunk uses "random"), "warm_start_extrapolate" (the new steps continue the
    previous chunk's last motion linearly), "head" (a learned guess head read off the prefill, saved
    beside the checkpoint as ``guess_head.json`` + ``guess_head.safetensors`` by ``pdvla sim
    train-guess``), "head_warm_start" (the previous chunk's unexecuted steps, the head after them).
    refine: "ngram" keeps a pool of the chunks the policy decoded (kept across episodes) and guesses the
    open tokens between Jacobi passes from it (``guesses.NgramPool``); "recycle" also pools every pass's
    outputs, the rejected ones included (rejection recycling, Jacobi Forcing); "none" keeps Jacobi's own.
    compile: decode on a static cache with a compiled forward: Jacobi's fixed-shape passes
    (``pdvla_generate.static``), or transformers' compiled static-cache recipe for "autoregressive".
    float32_logits: compute the LM head in float32 for every decoding (``precision.float32_logits``): a
    bfloat16 policy then rounds fewer logits to ties, so Jacobi leaves AR's chunk less often.
    bin_tolerance / early_exit: opt-in approximate Jacobi (``acceptance``), no longer AR's actions: a
    guessed action token is accepted within ``bin_tolerance`` bins of the model's choice (Spec-VLA's
    relaxed acceptance), or a block ends at the first pass that changes fewer than ``early_exit`` of its
    tokens (CEED-VLA's early exit). 0 / None (the defaults) decode exactly.
    temporal_ensemble_coeff: when set, the policy decodes a chunk every step and executes the
    exponentially weighted mean of every chunk's prediction for that step (LeRobot's ACT ensembler).
    on_malformed: what a chunk that breaks the action grammar does; the fallback rows are logged.
    state_noise: training only, the std of Gaussian noise on the robot's state features (type STATE,
    in their units; ENV features such as an object's position stay exact) in every training batch, so
    that the clone cannot copy its next action off the exact joint state (``TrainingCollator``). It is
    drawn from torch's global generator, which lerobot-train seeds (``--seed``) and restores on resume.
    call_log_path: append every decoded chunk (its tasks, token ids, passes and times) to this JSON-lines
    file, and a ``reset`` line at every episode start: the record of a run that LeRobot's own scripts
    drive (``lerobot-eval --policy.call_log_path=...``), where the policy object is out of reach.
    """

    n_obs_steps: int = 1
    chunk_size: int = 5
    n_action_steps: int = 5
    decoding: str = "jacobi"
    horizon: int | None = None
    horizon_auto: bool = False
    per_row: bool = True
    init: str = "random"
    refine: str = "none"
    compile: bool = False  # fixed-shape passes on a static cache, one compiled forward (AR: transformers' recipe)
    float32_logits: bool = False  # the LM head in float32 for both decoders (bf16 models: fewer ties, fewer flips)
    bin_tolerance: int = 0  # APPROXIMATE when > 0: accept a guessed action token within this many bins
    early_exit: int | None = None  # APPROXIMATE when set: end a block once a pass changes fewer tokens than this
    temporal_ensemble_coeff: float | None = None  # ACT's temporal ensembling (needs n_action_steps=1)
    state_noise: float = 0.0
    on_malformed: str = "constrained"  # re-decode a malformed chunk under the action grammar ("raise": error)
    instruction: str = ""  # used when a batch carries no "task"
    call_log_path: str | None = None  # JSON lines: every chunk's stats and tokens, a "reset" line per episode
    n_bins: int = 256
    zero_bin: bool = True
    state_bins: int = 256
    normalizer_mode: str = "q99"
    image_size: int = 32
    patch_size: int = 8
    text_hidden_size: int = 128
    text_intermediate_size: int = 256
    text_layers: int = 4
    text_heads: int = 4
    text_backbone: str = "llama"  # or "qwen3_5": the hybrid (linear + full attention) language model
    vision_hidden_size: int = 64
    vision_layers: int = 2
    seed: int = 0
    # Filled in from the dataset when the policy is first built; saved with every checkpoint.
    tasks: list[str] = field(default_factory=list)
    action_stats: dict[str, list[float]] | None = None
    state_stats: dict[str, list[float]] | None = None
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )
    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 0.0
    optimizer_grad_clip_norm: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.decoding not in DECODINGS:
            raise ValueError(f"decoding must be one of {DECODINGS}, got {self.decoding!r}")
        if self.init not in INITS:
            raise ValueError(f"init must be one of {INITS}, got {self.init!r}")
        if self.refine not in REFINERS:
            raise ValueError(f"refine must be one of {REFINERS}, got {self.refine!r}")
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                f"temporal ensembling decodes a chunk every step: set n_action_steps=1 "
                f"(got {self.n_action_steps}) or temporal_ensemble_coeff=None"
            )
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(f"need 1 <= n_action_steps <= chunk_size, got {self.n_action_steps}, {self.chunk_size}")
        if self.n_obs_steps != 1:
            raise ValueError(f"pdvla reads one observation per step, got n_obs_steps={self.n_obs_steps}")
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"horizon must be >= 1 or None, got {self.horizon}")
        if self.horizon_auto and self.horizon is not None:
            raise ValueError(f"horizon_auto picks the window itself: drop horizon={self.horizon} or horizon_auto")
        if isinstance(self.bin_tolerance, bool) or not isinstance(self.bin_tolerance, int) or self.bin_tolerance < 0:
            raise ValueError(f"bin_tolerance must be an integer >= 0 (0: exact), got {self.bin_tolerance!r}")
        if self.early_exit is not None and (not isinstance(self.early_exit, int) or self.early_exit < 1):
            raise ValueError(f"early_exit must be None (exact) or an integer >= 1, got {self.early_exit!r}")
        if self.bin_tolerance and self.early_exit is not None:
            raise ValueError("choose one approximate rule: bin_tolerance or early_exit, not both")
        if self.state_noise < 0:
            raise ValueError(f"state_noise is a standard deviation and must be >= 0, got {self.state_noise}")

    @property
    def state_keys(self) -> list[str]:
        """Proprioception and environment-state inputs, concatenated in this order into the prompt."""
        return [k for k, ft in self.input_features.items() if ft.type.name in ("STATE", "ENV")]

    def state_noise_std(self) -> list[float] | None:
        """Per-dimension training noise over the concatenated ``state_keys`` (None without noise)."""
        if not self.state_noise:
            return None
        return [
            self.state_noise if self.input_features[k].type.name == "STATE" else 0.0
            for k in self.state_keys
            for _ in range(int(self.input_features[k].shape[0]))
        ]

    @property
    def camera_keys(self) -> list[str]:
        return [k for k, ft in self.input_features.items() if ft.type.name == "VISUAL"]

    @property
    def action_dim(self) -> int:
        (feature,) = self.output_features.values()
        return int(feature.shape[0])

    @property
    def state_dim(self) -> int:
        return sum(int(self.input_features[k].shape[0]) for k in self.state_keys)

    def vla_config(self) -> VLAConfig:
        """The underlying VLA's config for these features."""
        cameras = tuple(k.rsplit(".", 1)[-1] for k in self.camera_keys)
        if not cameras:
            raise ValueError("pdvla needs at least one camera among the input features (observation.images.*)")
        return VLAConfig(
            chunk_size=self.chunk_size,
            action_dim=self.action_dim,
            n_bins=self.n_bins,
            zero_bin=self.zero_bin,
            normalizer_mode=self.normalizer_mode,
            state_dim=self.state_dim,
            state_bins=self.state_bins,
            num_images=len(cameras),
            camera_names=cameras,
            image_size=self.image_size,
            patch_size=self.patch_size,
            text_hidden_size=self.text_hidden_size,
            text_intermediate_size=self.text_intermediate_size,
            text_layers=self.text_layers,
            text_heads=self.text_heads,
            text_kv_heads=self.text_heads,
            text_backbone=self.text_backbone,
            vision_hidden_size=self.vision_hidden_size,
            vision_intermediate_size=2 * self.vision_hidden_size,
            vision_layers=self.vision_layers,
            seed=self.seed,
        )

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay, grad_clip_norm=self.optimizer_grad_clip_norm
        )

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        if not self.camera_keys:
            raise ValueError("pdvla needs at least one camera among the input features (observation.images.*)")
        if len(self.output_features) != 1:
            raise ValueError(f"pdvla predicts one action feature, got {list(self.output_features)}")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
