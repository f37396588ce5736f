"""Newline-delimited JSON-RPC 2.0 over a local socket: codec, dispatcher, server, client.

Used by the daemon's API socket and by the emulator's control socket. See
:mod:`cablectl.rpc.codec` for the wire decisions and the error-code table.
"""

from __future__ import annotations

from cablectl.errors import ApiError, RpcError
from cablectl.rpc.client import RpcClient, call_sync
from cablectl.rpc.codec import (
    INTERNAL_ERROR,
    INVALID_PARAMS,
    INVALID_REQUEST,
    LINE_TOO_LONG,
    METHOD_NOT_FOUND,
    NOT_READY,
    OUT_OF_RANGE,
    PARSE_ERROR,
    REJECTED,
    SERVER_BUSY,
    TIMEOUT,
    UNREACHABLE,
    ErrorCode,
    ErrorObject,
    ErrorResponse,
    Notification,
    Request,
    SuccessResponse,
    encode_message,
    parse_request,
    parse_server_message,
)
from cablectl.rpc.context import ClientContext, PeerCredentials, ServerStats
from cablectl.rpc.dispatcher import Dispatcher, NoParams
from cablectl.rpc.server import RpcServer, ServerConfig, serve_socket, serve_tcp, serve_unix

__all__ = [
    "INTERNAL_ERROR",
    "INVALID_PARAMS",
    "INVALID_REQUEST",
    "LINE_TOO_LONG",
    "METHOD_NOT_FOUND",
    "NOT_READY",
    "OUT_OF_RANGE",
    "PARSE_ERROR",
    "REJECTED",
    "SERVER_BUSY",
    "TIMEOUT",
    "UNREACHABLE",
    "ApiError",
    "ClientContext",
    "Dispatcher",
    "ErrorCode",
    "ErrorObject",
    "ErrorResponse",
    "NoParams",
    "Notification",
    "PeerCredentials",
    "Request",
    "RpcClient",
    "RpcError",
    "RpcServer",
    "ServerConfig",
    "ServerStats",
    "SuccessResponse",
    "call_sync",
    "encode_message",
    "parse_request",
    "parse_server_message",
    "serve_socket",
    "serve_tcp",
    "serve_unix",
]
