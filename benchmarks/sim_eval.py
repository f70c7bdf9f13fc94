"""Closed-loop AR vs Jacobi in MuJoCo: ``python benchmarks/sim_eval.py [--episodes 50]``.

Same as ``pdvla sim eval``; with no ``--run`` it evaluates the checkpoints shipped in ``checkpoints/``
and writes ``benchmarks/results/sim_eval.{json,md}`` and the PNG plots. Run it in ``.venv-sim``.
"""

import sys

from pdvla_generate.policies import checkpoint_path
from pdvla_generate.sim.cli import main

SHIPPED = {"so101": checkpoint_path("so101_pdvla_dagger"), "aloha": checkpoint_path("aloha_pdvla")}

if __name__ == "__main__":
    args = sys.argv[1:]
    if "--run" not in args:
        args += [f"--run={env}={path}" for env, path in SHIPPED.items() if (path / "config.json").exists()]
    main(["eval", *args])
