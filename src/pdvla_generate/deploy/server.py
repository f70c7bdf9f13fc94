"""LeRobot's async policy server, serving pdvla and pi0_fast (with Jacobi decoding) too.

``python -m lerobot.async_inference.policy_server`` accepts only the policy types in
``lerobot.async_inference.constants.SUPPORTED_POLICIES``, and does not import LeRobot plugins. This
launcher imports the installed plugins (which register ``pdvla`` and, with ``$PDVLA_PI0_FAST``, turn Jacobi
on for pi0_fast), adds the two types to that list, and starts LeRobot's own server: same gRPC service,
same arguments. Four differences:

* what a client sends is unpickled by an allow-list unpickler (:mod:`.payloads`): a pickle naming anything
  but the types of a policy spec or an observation is refused, logged, and nothing it names runs. A policy
  spec may name only a checkpoint folder inside the directories given by ``--checkpoint_dir`` (repeatable;
  default: the shipped checkpoints). It still binds to 127.0.0.1 unless ``--host`` says otherwise: the gRPC
  channel is neither encrypted nor authenticated, so anyone who reaches the port can drive the robot, unless
  ``PDVLA_DEPLOY_TOKEN`` is set (:mod:`.token`: then every call without that shared secret is refused);
* a warm-starting pdvla policy learns how many actions of its last chunk the robot ran (the
  observations' timesteps say), since the client asks for a chunk before its queue runs dry;
* two of LeRobot's timing rules are changed (``--lerobot_timing=true`` restores both, for comparison):
  a chunk's first action is numbered for the tick after the observation (LeRobot numbers it for the
  tick of the action the robot had just run, so the client drops it as stale and runs every later
  action one tick early), and observations are not skipped as "too similar" to the last one decoded
  (LeRobot skips those within 1.0 in joint space, a degree-sized step: our sim robots' states are in
  metres and radians, so it skipped nearly every observation not sent with an empty queue);
* an observation that does not fit the features the client announced (a missing value, a wrong image
  shape, a non-finite number) is refused with an error that names what is wrong, and the server keeps
  serving; so is a payload that does not unpickle.

Usage: ``pdvla deploy serve --port=8080 --policy.decoding=jacobi --policy.init=warm_start --policy.refine=ngram``
(every ``PolicyServerConfig`` argument works; ``--policy.*`` sets the decoder of every pdvla policy the
clients ask for, which otherwise decodes as its checkpoint's ``config.json`` says).
"""

from __future__ import annotations

import logging
import pickle  # nosec: only its exception types; payloads go through payloads.safe_loads
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .payloads import RefusedPayload, checkpoint_problem, safe_loads, safe_pickle_module
from .token import TOKEN_ENV, TokenCheck, token_from_env

__all__ = [
    "CHECKPOINT_DIR_OPTION",
    "LEROBOT_TIMING_OPTION",
    "DECODER_OPTIONS",
    "DEFAULT_HOST",
    "EXTRA_POLICIES",
    "checkpoint_dirs",
    "decoder_overrides",
    "decoding_of",
    "lerobot_timing",
    "main",
    "observation_problems",
    "serve",
    "server_config",
]

EXTRA_POLICIES = ("pdvla", "pi0_fast")
DEFAULT_HOST = "127.0.0.1"
DECODER_OPTIONS = ("decoding", "horizon", "horizon_auto", "per_row", "init", "refine", "compile", "seed",
                   "on_malformed", "float32_logits", "bin_tolerance", "early_exit")  # fmt: skip


def decoder_overrides(argv: Sequence[str]) -> tuple[dict[str, Any], list[str]]:
    """Split ``--policy.<option>=<value>`` (the pdvla decoder's options, as ``lerobot-rollout`` takes them)
    from the server's own arguments. The async client names only a checkpoint, so without these the server
    decodes as that checkpoint's ``config.json`` says."""
    overrides, rest = {}, []
    for arg in argv:
        if not arg.startswith("--policy."):
            rest.append(arg)
            continue
        key, sep, text = arg[len("--policy.") :].partition("=")
        if key not in DECODER_OPTIONS or not sep:
            raise SystemExit(f"pdvla deploy serve: {arg!r} is not a decoder option; use --policy.<name>=<value> with "
                             f"a name of {list(DECODER_OPTIONS)} (or PDVLA_PI0_FAST=jacobi for pi0_fast)")
        overrides[key] = _value(text)
    return overrides, rest


CHECKPOINT_DIR_OPTION = "--checkpoint_dir="


def checkpoint_dirs(argv: Sequence[str]) -> tuple[list[Path], list[str]]:
    """Split ``--checkpoint_dir=DIR`` (repeatable) from the other arguments: the folders whose checkpoints a
    client may ask for. Without any, the shipped checkpoints only."""
    dirs = [Path(a[len(CHECKPOINT_DIR_OPTION) :]) for a in argv if a.startswith(CHECKPOINT_DIR_OPTION)]
    rest = [a for a in argv if not a.startswith(CHECKPOINT_DIR_OPTION)]
    if not dirs:
        from ..policies import checkpoint_path

        dirs = [checkpoint_path("so101_pdvla_dagger").parent]
    missing = [str(d) for d in dirs if not d.is_dir()]
    if missing:
        raise SystemExit(f"pdvla deploy serve: --checkpoint_dir {missing} is not a folder")
    return dirs, rest


LEROBOT_TIMING_OPTION = "--lerobot_timing="


def lerobot_timing(argv: Sequence[str]) -> tuple[bool, list[str]]:
    """Split ``--lerobot_timing=true|false`` from the other arguments: true keeps LeRobot's own chunk
    numbering and similarity filter (see the module's docstring), false (the default) ours."""
    values = [a[len(LEROBOT_TIMING_OPTION) :] for a in argv if a.startswith(LEROBOT_TIMING_OPTION)]
    rest = [a for a in argv if not a.startswith(LEROBOT_TIMING_OPTION)]
    value = _value(values[-1]) if values else False
    if not isinstance(value, bool):
        raise SystemExit(f"pdvla deploy serve: --lerobot_timing takes true or false, not {values[-1]!r}")
    return value, rest


def _value(text: str) -> Any:
    lowered = text.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in ("none", "null"):
        return None
    try:
        return int(text)
    except ValueError:
        return text.strip()


def observation_problems(observation: Any, features: dict[str, dict]) -> list[str]:
    """What keeps ``observation`` (a robot's raw dict) from matching LeRobot dataset ``features``."""
    if not isinstance(observation, dict):
        return [f"the observation is a {type(observation).__name__}, not a dict of the robot's values"]
    problems = []
    for key, feature in features.items():
        if feature.get("dtype") in ("image", "video"):
            camera = key.rsplit(".", 1)[-1]
            image = observation.get(camera)
            shape = tuple(feature["shape"])
            if image is None:
                problems.append(f"camera {camera!r} is missing")
            elif not isinstance(image, np.ndarray) or image.shape != shape:
                got = getattr(image, "shape", type(image).__name__)
                problems.append(f"camera {camera!r} is {got}, the robot announced {shape}")
            continue
        for name in feature.get("names") or []:
            value = observation.get(name)
            if value is None:
                problems.append(f"{name!r} is missing")
            elif not isinstance(value, (int, float, np.floating, np.integer)) or not np.isfinite(value):
                problems.append(f"{name!r} is {value!r}, not a finite number")
    return problems


def decoding_of(policy: Any) -> str:
    """How a served policy decodes its action tokens: what a user checks before timing a deployment."""
    config = getattr(policy, "config", None)
    if getattr(config, "type", None) == "pdvla":
        extras = [f"{key}={getattr(config, key)}" for key in ("init", "refine") if getattr(config, key, None)]
        return f"{config.decoding} ({', '.join(extras)})" if config.decoding == "jacobi" else config.decoding
    if getattr(config, "type", None) == "pi0_fast":
        from ..lerobot.pi0_fast import is_jacobi_enabled

        return "jacobi" if is_jacobi_enabled(policy) else "autoregressive (set PDVLA_PI0_FAST=jacobi for Jacobi)"
    return "its own"


def _server_class(overrides: dict[str, Any], allowed: Sequence[Path] = (), stock_timing: bool = False) -> type:
    from lerobot.async_inference import policy_server
    from lerobot.async_inference.policy_server import PolicyServer

    policy_server.pickle = safe_pickle_module()  # LeRobot's own loads of specs and observations: the allow-list

    class CheckedPolicyServer(PolicyServer):
        """LeRobot's server with payloads unpickled by the allow-list, checkpoints confined to the allowed
        folders and observations checked against the client's announced features."""

        decoder = overrides
        checkpoint_dirs = list(allowed)
        lerobot_timing = stock_timing

        def _time_action_chunk(self, t_0: float, action_chunk: list, i_0: int) -> list:
            """LeRobot's, with the first action numbered for the tick after the observation's: the
            observation's timestep is the last action the robot ran, and the client drops every action
            numbered at or before it. The timestamps still start at the observation's capture."""
            return super()._time_action_chunk(t_0, action_chunk, i_0 if self.lerobot_timing else i_0 + 1)

        def _obs_sanity_checks(self, obs: Any, previous_obs: Any) -> bool:
            """LeRobot's checks, or (ours) only "this timestep was decoded already": a robot that moves
            slowly still needs its newest observation decoded when the client asks."""
            if self.lerobot_timing:
                return super()._obs_sanity_checks(obs, previous_obs)
            with self._predicted_timesteps_lock:
                return obs.get_timestep() not in self._predicted_timesteps

        def _refuse(self, context: Any, message: str) -> None:
            import grpc

            self.logger.error(message)
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, message)

        def SendObservations(self, request_iterator: Any, context: Any) -> Any:  # noqa: N802 (gRPC's name)
            try:
                return super().SendObservations(request_iterator, context)
            except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, TypeError, ValueError) as error:
                self._refuse(context, f"refused an observation that is not a pickled TimedObservation: {error}")

        def _enqueue_observation(self, obs: Any) -> bool:
            raw = obs.get_observation() if hasattr(obs, "get_observation") else obs
            if self.lerobot_features is None:
                self.logger.error("refused an observation: no client has sent its policy instructions yet")
                return False
            problems = observation_problems(raw, self.lerobot_features)
            if problems:
                step = obs.get_timestep() if hasattr(obs, "get_timestep") else "?"
                self.logger.error(
                    f"refused observation #{step}: {'; '.join(problems)}. It does not match the features the "
                    "client announced with its policy instructions; the server keeps serving."
                )
                return False
            return super()._enqueue_observation(obs)

        def _override_decoder(self, context: Any) -> None:
            import dataclasses

            import grpc

            if getattr(self.policy.config, "type", None) != "pdvla":
                message = (f"--policy.* decoder options apply to pdvla policies, and this client asked for "
                           f"{self.policy.config.type}; for pi0_fast start the server with PDVLA_PI0_FAST=jacobi")
                self.logger.error(message)
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, message)
            try:
                dataclasses.replace(self.policy.config, **self.decoder)  # the config's own checks, on a copy
            except ValueError as error:
                self.logger.error(f"the server's --policy.* options do not fit this policy: {error}")
                context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(error))
            for key, value in self.decoder.items():
                setattr(self.policy.config, key, value)

        def _predict_action_chunk(self, observation_t: Any) -> Any:
            """LeRobot's step, after telling a warm-starting policy how many actions of its previous
            chunk the robot has run: the client asks for the next chunk before its queue is empty."""
            step = observation_t.get_timestep()
            previous = getattr(self, "_previous_chunk_step", None)
            if hasattr(self.policy, "executed_steps") and previous is not None:
                chunk = int(getattr(self.policy.config, "chunk_size", self.actions_per_chunk))
                self.policy.executed_steps = min(max(step - previous, 0), chunk)
            self._previous_chunk_step = step
            return super()._predict_action_chunk(observation_t)

        def _check_spec(self, data: bytes, context: Any) -> None:
            """Refuse a spec that does not unpickle by the allow-list or names a checkpoint outside the folders."""
            from lerobot.async_inference.helpers import RemotePolicyConfig

            try:
                spec = safe_loads(data)
            except (RefusedPayload, pickle.UnpicklingError, EOFError, AttributeError, ImportError, TypeError,
                    ValueError) as error:  # fmt: skip
                return self._refuse(context, f"refused policy instructions from {context.peer()}: {error}")
            if not isinstance(spec, RemotePolicyConfig):
                return self._refuse(context, f"refused policy instructions: a {type(spec).__name__}, not a "
                                             "RemotePolicyConfig")  # fmt: skip
            problem = checkpoint_problem(spec.pretrained_name_or_path, self.checkpoint_dirs)
            if problem is not None:
                return self._refuse(context, f"{problem} (client {context.peer()})")
            return None

        def SendPolicyInstructions(self, request: Any, context: Any) -> Any:  # noqa: N802 (gRPC's name)
            self._previous_chunk_step = None  # a new policy: no chunk of it ran yet
            self._check_spec(request.data, context)
            reply = super().SendPolicyInstructions(request, context)
            if getattr(self, "policy", None) is not None and self.decoder:
                self._override_decoder(context)
            if getattr(self, "policy", None) is not None:
                self.logger.info(f"serving {type(self.policy).__name__} with {decoding_of(self.policy)} decoding")
            return reply

    return CheckedPolicyServer


def allow_policies() -> list[str]:
    """Import LeRobot's plugins and add pdvla and pi0_fast to the server's policy list (in place)."""
    from lerobot.async_inference import constants
    from lerobot.utils.import_utils import register_third_party_plugins

    register_third_party_plugins()
    for name in EXTRA_POLICIES:
        if name not in constants.SUPPORTED_POLICIES:
            constants.SUPPORTED_POLICIES.append(name)
    return constants.SUPPORTED_POLICIES


def server_config(argv: Sequence[str]) -> Any:
    """LeRobot's ``PolicyServerConfig`` from ``argv``, on 127.0.0.1 unless ``--host`` is given."""
    import draccus
    from lerobot.async_inference.configs import PolicyServerConfig

    argv = list(argv)
    if not any(arg.startswith("--host") for arg in argv):
        argv.append(f"--host={DEFAULT_HOST}")
    return draccus.parse(PolicyServerConfig, args=argv)


def serve(argv: Sequence[str]) -> None:
    """Parse LeRobot's ``PolicyServerConfig`` from ``argv`` and serve until interrupted."""
    from concurrent import futures

    import grpc
    from lerobot.transport import services_pb2_grpc

    overrides, argv = decoder_overrides(argv)
    allowed, argv = checkpoint_dirs(argv)
    stock_timing, argv = lerobot_timing(argv)
    config = server_config(argv)
    allow_policies()
    policy_server = _server_class(overrides, allowed, stock_timing)(config)
    token = token_from_env()
    checks = [TokenCheck(token, policy_server.logger)] if token else []
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=4), interceptors=checks)
    services_pb2_grpc.add_AsyncInferenceServicer_to_server(policy_server, server)
    if not server.add_insecure_port(f"{config.host}:{config.port}"):
        raise OSError(f"cannot bind {config.host}:{config.port}; is another server on that port?")
    server.start()
    policy_server.logger.info(f"PolicyServer (pdvla launcher) on {config.host}:{config.port}; checkpoints from "
                              f"{', '.join(str(d) for d in allowed)}; {'LeRobot' if stock_timing else 'our'} timing; "
                              f"{'calls must carry the token' if token else f'no token ({TOKEN_ENV} unset)'}")
    try:
        server.wait_for_termination()
    except KeyboardInterrupt:
        server.stop(grace=1).wait()


def main(argv: Sequence[str] | None = None) -> None:
    logging.basicConfig(level=logging.INFO)
    serve(sys.argv[1:] if argv is None else argv)


if __name__ == "__main__":
    main()
