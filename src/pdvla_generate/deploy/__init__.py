"""Deployment through LeRobot's own tools: the sim robot (``--robot.type=pdvla_sim``, :mod:`.sim_robot`, its
spec table :mod:`.sim_specs`), the policy server launcher that serves pdvla and pi0_fast (:mod:`.server`), the
robot client with reconnection (:mod:`.client`), what both accept off the wire (:mod:`.payloads`, the
allow-list unpickler; :mod:`.token`, the optional shared secret), ``lerobot-rollout`` with a latency probe
(:mod:`.rollout`) and the deployment benchmark (:mod:`.bench`, its slow network in :mod:`.faults`). The modules
need lerobot (``.[sim]``, ``bash scripts/sim_venv.sh``); this package file imports none of them, so
``pdvla deploy --help`` works without it."""
