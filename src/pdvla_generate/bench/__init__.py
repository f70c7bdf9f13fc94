"""Benchmarks, each measuring AR and its alternatives in the same run and reporting ratios.

- ``pdvla bench`` (:mod:`.vla`): the trained VLA on observations replayed from a recorded dataset
  (:mod:`.replay`), AR against Jacobi (each horizon and init), prompt-lookup and assisted generation,
  measured by :mod:`.trials` and reported by :mod:`.speed_report`;
- ``pdvla bench scaling`` (:mod:`.scaling`): the cost of one pass per block size, and a 7B projection;
- ``pdvla bench batches`` (:mod:`.batches`): AR against Jacobi at batch sizes 1 to 50;
- ``pdvla bench eval`` (:mod:`.eval_batches`): the closed loop at ``lerobot-eval --eval.batch_size=N``;
- ``pdvla bench suite`` (:mod:`.suite`): a standard multi-task suite (Meta-World) through ``lerobot-eval`` itself;
- ``pdvla bench precision`` (:mod:`.precision`): bf16 against fp32 in closed loop (flip rate, success);
- ``pdvla bench approximate`` (:mod:`.approximate`): the approximate rules' trade against exact AR, same seeds;
- ``pdvla bench model`` (:mod:`.generic`): any causal LM folder or tiny built-in model on synthetic prompts.
"""

from __future__ import annotations

from collections.abc import Sequence

from ..help_listing import listing
from ..machine import pin_threads

__all__ = ["SUBCOMMANDS", "main"]

SUBCOMMANDS = {
    "vla": "the trained VLA on replayed observations: AR, Jacobi, prompt lookup, assisted (the default)",
    "scaling": "the cost of one pass per block size, and a 7B projection",
    "model": "any local causal LM folder, or a tiny built-in one, on synthetic prompts",
    "pi0_fast": "LeRobot's pi0_fast, AR against Jacobi (needs .venv-sim)",
    "overhead": "the host cost of one pass: Jacobi at horizon 1 against AR, eager and compiled",
    "batches": "AR against Jacobi (joint, row by row, horizon=auto) at batch sizes 1..50 on replayed observations",
    "eval": "the closed loop at lerobot-eval --eval.batch_size=N (eval_policy): AR against Jacobi (needs .venv-sim)",
    "suite": "a multi-task suite (Meta-World MT10) through lerobot-eval itself: AR against Jacobi (needs .venv-sim)",
    "precision": "bf16 against fp32 in closed loop: success and how often Jacobi's chunk leaves AR's (needs .venv-sim)",
    "approximate": "relaxed acceptance and early exit against exact AR on the same seeds (reads sim eval runs)",
    "gpu": "the one-shot accelerator benchmark (benchmarks/gpu.sh): four decoders per dtype, 7B pass cost",
}


def overview() -> str:
    return f"subcommands (pdvla bench <subcommand> --help for its options):\n{listing(SUBCOMMANDS, 'pdvla bench ')}"


def main(argv: Sequence[str] | None = None) -> object:
    """``pdvla bench [vla|scaling|model|pi0_fast] [options]``; without a subcommand, the VLA benchmark."""
    argv = list(argv or [])
    if argv and argv[0] in ("-h", "--help"):
        print(overview() + "\n")
    command = argv.pop(0) if argv and argv[0] in SUBCOMMANDS else "vla"
    if not any(a in ("-h", "--help") for a in argv):
        pin_threads()
    if command == "scaling":
        from .scaling import main as run
    elif command == "model":
        from .generic import main as run
    elif command == "pi0_fast":
        from .pi0_fast import main as run
    elif command == "overhead":
        from .overhead import main as run
    elif command == "batches":
        from .batches import main as run
    elif command == "eval":
        from .eval_batches import main as run
    elif command == "suite":
        from .suite import main as run
    elif command == "precision":
        from .precision import main as run
    elif command == "approximate":
        from .approximate import main as run
    elif command == "gpu":
        from .gpu import main as run
    else:
        from .vla import main as run
    return run(argv)
