"""An optional shared secret between the robot client and the policy server, in the gRPC metadata.

LeRobot's channel is neither encrypted nor authenticated: anyone who reaches the port may load a policy,
send observations and read actions. With ``PDVLA_DEPLOY_TOKEN`` set (the same value on both machines; an
environment variable, so it shows in no process list), the server refuses every call that does not carry
it (``UNAUTHENTICATED``, logged with the peer), and the client sends it with every call. The token is sent
in clear text, so it keeps out peers that cannot read the traffic (a robot network shared with other
machines), not one that can: for that, an SSH tunnel or a VPN.
"""

from __future__ import annotations

import hmac
import logging
import os
from collections import namedtuple
from collections.abc import Callable
from typing import Any

import grpc

__all__ = ["METADATA_KEY", "TOKEN_ENV", "TokenCheck", "with_token", "token_from_env"]

TOKEN_ENV = "PDVLA_DEPLOY_TOKEN"
METADATA_KEY = "x-pdvla-token"
_MIN_LENGTH = 16


def token_from_env(environ: dict[str, str] | None = None) -> str | None:
    """The shared secret, or None when it is not set; a short one is an error that says how to make one."""
    token = (os.environ if environ is None else environ).get(TOKEN_ENV, "").strip()
    if not token:
        return None
    if len(token) < _MIN_LENGTH:
        raise SystemExit(f"{TOKEN_ENV} holds {len(token)} characters; use at least {_MIN_LENGTH}, e.g. "
                         "`python -c 'import secrets; print(secrets.token_urlsafe(32))'`")  # fmt: skip
    return token


class TokenCheck(grpc.ServerInterceptor):
    """Server side: every call must carry the token; the others are aborted before any handler runs."""

    def __init__(self, token: str, logger: logging.Logger | None = None) -> None:
        self._token = token.encode()
        self._logger = logger or logging.getLogger(__name__)

    def intercept_service(self, continuation: Callable, details: grpc.HandlerCallDetails) -> Any:
        handler = continuation(details)
        sent = dict(details.invocation_metadata or ()).get(METADATA_KEY, "")
        if handler is None or hmac.compare_digest(str(sent).encode(), self._token):
            return handler

        def refuse(request: Any, context: grpc.ServicerContext) -> Any:
            message = f"refused {details.method} from {context.peer()}: no valid {TOKEN_ENV} token"
            self._logger.error(message)
            context.abort(grpc.StatusCode.UNAUTHENTICATED, message)

        if handler.request_streaming:
            return grpc.stream_unary_rpc_method_handler(refuse)
        return grpc.unary_unary_rpc_method_handler(refuse)


_FIELDS = ("method", "timeout", "metadata", "credentials", "wait_for_ready", "compression")


class _Details(namedtuple("_Details", _FIELDS), grpc.ClientCallDetails):
    """A call's details with the metadata replaced (gRPC's own are read-only)."""


class _AddToken(grpc.UnaryUnaryClientInterceptor, grpc.StreamUnaryClientInterceptor):
    def __init__(self, token: str) -> None:
        self._metadata = (METADATA_KEY, token)

    def _details(self, details: grpc.ClientCallDetails) -> _Details:
        fields = {name: getattr(details, name, None) for name in _FIELDS}
        return _Details(**{**fields, "metadata": [*(fields["metadata"] or ()), self._metadata]})

    def intercept_unary_unary(self, continuation: Callable, details: Any, request: Any) -> Any:
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation: Callable, details: Any, request_iterator: Any) -> Any:
        return continuation(self._details(details), request_iterator)


def with_token(channel: grpc.Channel, token: str | None) -> grpc.Channel:
    """Client side: ``channel`` with the token added to every call's metadata (unchanged without a token)."""
    return channel if token is None else grpc.intercept_channel(channel, _AddToken(token))
