"""Telemetry over Zenoh: schemas, options, the publisher adapter, the live monitor.

The only package of the project that imports zenoh (style item 9: Zenoh behind one adapter).
See docs/telemetry.md for the key list, rates, schemas and how the processes use it.
"""

from telemetry.keys import alive_key, key_expr
from telemetry.options import (
    TelemetryConfigError,
    TelemetryError,
    ZenohOptions,
    add_zenoh_arguments,
    build_config,
    options_from_args,
)
from telemetry.publisher import TelemetryConnectError, TelemetryPublisher

__all__ = [
    "TelemetryError",
    "TelemetryConfigError",
    "TelemetryConnectError",
    "TelemetryPublisher",
    "ZenohOptions",
    "add_zenoh_arguments",
    "build_config",
    "options_from_args",
    "alive_key",
    "key_expr",
]
