"""Offline swing-up references: the OCP (CasADi + IPOPT), the file format, the server node.

Library modules (``ocp``, ``reference_file``, ``generate``) do not import rclpy; ``node`` does.
"""

from .reference_file import (
    FORMAT_VERSION,
    MODES,
    Reference,
    ReferenceFileError,
    load_reference,
    load_shipped_reference,
    shipped_reference_path,
)

__all__ = [
    "FORMAT_VERSION", "MODES", "Reference", "ReferenceFileError", "load_reference",
    "load_shipped_reference", "shipped_reference_path",
]
