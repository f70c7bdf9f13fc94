"""pdvla-generate: exact parallel (Jacobi) decoding of action chunks for Hugging Face VLAs."""

from importlib import resources

from .acceptance import BinTolerance, EarlyExit
from .api import DECODINGS, JacobiGenerationMixin, disable, enable, install_enable_hint, is_enabled, last_stats
from .cache import CacheRollbackError
from .guess_head import GuessHead, GuessHeadConfig, GuessHeadError
from .guesses import NgramPool, StepExtrapolation, make_initial_guess
from .jacobi import accepted_length, jacobi_generate
from .precision import float32_logits
from .sampling import GumbelNoise, sampling_processors
from .static import compiled_ar_kwargs
from .stats import JacobiDecoderOnlyOutput, JacobiEncoderDecoderOutput, JacobiStats
from .support import UnsupportedModelError

__version__ = "0.1.0"

install_enable_hint()

__all__ = [
    "DECODINGS",
    "BinTolerance",
    "CacheRollbackError",
    "EarlyExit",
    "GuessHead",
    "GuessHeadConfig",
    "GuessHeadError",
    "GumbelNoise",
    "JacobiDecoderOnlyOutput",
    "JacobiEncoderDecoderOutput",
    "JacobiGenerationMixin",
    "JacobiStats",
    "NgramPool",
    "StepExtrapolation",
    "UnsupportedModelError",
    "__version__",
    "accepted_length",
    "compiled_ar_kwargs",
    "custom_generate_path",
    "disable",
    "enable",
    "float32_logits",
    "is_enabled",
    "jacobi_generate",
    "last_stats",
    "make_initial_guess",
    "sampling_processors",
]


def custom_generate_path() -> str:
    """Folder holding ``custom_generate/generate.py``: pass it as ``generate(custom_generate=...)`` or copy it."""
    return str(resources.files(__package__))
