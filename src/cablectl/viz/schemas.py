"""JSON schemas of the viewers' JSON channels and of the bridge's services.

Foxglove shows these to the user (message paths in plots, the service call panel's request
template). The service request schemas mirror the daemon API's params (protocol.md §2.3); the
daemon still validates every request itself, so a request the schema allows but the daemon
refuses comes back as a service error with the daemon's message.
"""

from __future__ import annotations

from typing import Any, Final

__all__ = [
    "SERVICE_REQUEST_SCHEMAS",
    "STATUS_SCHEMA",
    "TELEMETRY_SCHEMA",
]

_NUM: Final = {"type": ["number", "null"]}

_ARC: Final = {
    "type": "object",
    "properties": {
        "segment": {"type": "integer"},
        "s_m": {"type": "number"},
        "kappa_per_m": {"type": "number"},
        "phi_rad": {"type": "number"},
        "bend_deg": {"type": "number"},
    },
}

TELEMETRY_SCHEMA: Final[dict[str, Any]] = {
    "title": "cablectl.Telemetry",
    "description": "One daemon sample: per cable target/measured/duty/fault, arcs, tip, link.",
    "type": "object",
    "properties": {
        "board_time_us": {"type": ["integer", "null"]},
        "moving": {"type": "boolean"},
        "estopped": {"type": "boolean"},
        "estop_button": {"type": "boolean"},
        "link_state": {"type": ["string", "null"]},
        "axes": {
            "type": "array",
            "items": {
                "type": "object",
                "properties": {
                    "cable": {"type": "integer"},
                    "segment": {"type": "integer"},
                    "target_mm": _NUM,
                    "measured_mm": _NUM,
                    "error_mm": _NUM,
                    "duty_permille": _NUM,
                    "fault": {"type": ["string", "null"]},
                },
            },
        },
        "arcs": {"type": ["array", "null"], "items": _ARC},
        "target_arcs": {"type": ["array", "null"], "items": _ARC},
        "tip_position_m": {"type": ["array", "null"], "items": {"type": "number"}},
        "target_tip_position_m": {"type": ["array", "null"], "items": {"type": "number"}},
        "tip_error_mm": _NUM,
        "link": {"type": "object", "additionalProperties": {"type": ["number", "null"]}},
        "status_age_s": _NUM,
    },
}

STATUS_SCHEMA: Final[dict[str, Any]] = {
    "title": "cablectl.Status",
    "description": "The daemon's get_status answer (protocol.md §2.4), polled at a low rate.",
    "type": "object",
}

_FINITE: Final = {"type": "number"}

SERVICE_REQUEST_SCHEMAS: Final[dict[str, dict[str, Any]]] = {
    "set_cable_lengths": {
        "title": "cablectl.SetCableLengths",
        "type": "object",
        "properties": {
            "lengths_mm": {"type": "array", "items": _FINITE, "minItems": 6, "maxItems": 6}
        },
        "required": ["lengths_mm"],
        "additionalProperties": False,
    },
    "set_arcs": {
        "title": "cablectl.SetArcs",
        "type": "object",
        "properties": {
            "segments": {
                "type": "array",
                "minItems": 2,
                "maxItems": 2,
                "items": {
                    "type": "object",
                    "properties": {
                        "kappa_per_m": {"type": "number", "minimum": 0},
                        "phi_rad": _FINITE,
                    },
                    "required": ["kappa_per_m", "phi_rad"],
                    "additionalProperties": False,
                },
            }
        },
        "required": ["segments"],
        "additionalProperties": False,
    },
    "set_tip": {
        "title": "cablectl.SetTip",
        "type": "object",
        "properties": {
            "position_m": {"type": "array", "items": _FINITE, "minItems": 3, "maxItems": 3},
            "direction": {"type": "array", "items": _FINITE, "minItems": 3, "maxItems": 3},
        },
        "required": ["position_m"],
        "additionalProperties": False,
    },
    "stop": {"title": "cablectl.Stop", "type": "object", "additionalProperties": False},
    "estop": {"title": "cablectl.Estop", "type": "object", "additionalProperties": False},
    "reset": {"title": "cablectl.Reset", "type": "object", "additionalProperties": False},
}
