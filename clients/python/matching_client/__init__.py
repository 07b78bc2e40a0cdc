"""matching_client: the Python client of matchingd (see the README)."""

from .client import (
    Client,
    ClientError,
    DaemonTimeout,
    Frame,
    Refused,
    Subscription,
    monotonic_nanos,
)
from .wire import CLOUD_POINT_DTYPE

__all__ = [
    "CLOUD_POINT_DTYPE",
    "Client",
    "ClientError",
    "DaemonTimeout",
    "Frame",
    "Refused",
    "Subscription",
    "monotonic_nanos",
]
