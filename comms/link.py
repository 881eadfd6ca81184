"""The one interface every outside link implements, so the daemon knows no protocol.

Topics (the Zenoh key space of docs/zenoh.md names them; other links map them their own way):

    alarm              AlarmEvent dict (schema "towerwatch.alarm/1"), reliable, stored first
    config             config-change event dict, reliable, stored first
    state              unit status dict, about 1 Hz
    objects            per-frame tracks, best effort
    snapshot/{seq}     JPEG bytes of the annotated frame for event seq (metadata as attachment)

Requests coming back from the outside (config get/set, event history) are answered by the
``UnitServices`` the daemon hands to each link; every config change goes through
``UnitServices.set_config``, i.e. the single validate -> apply -> persist -> audit path.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, Protocol

RELIABLE_TOPICS = ("alarm", "config")


class UnitServices(Protocol):
    def get_config(self) -> dict[str, Any]:
        """The effective config (nested dict)."""

    def set_config(self, changes: dict[str, Any], source: str) -> dict[str, Any]:
        """Validate and apply a change; the new effective config. Raises ConfigError naming the
        key; nothing changes then."""

    def events_since(self, seq: int, limit: int = 1000) -> list[dict[str, Any]]:
        """Stored events with sequence number > seq, oldest first."""


class Link(ABC):
    """A connection to the outside world (Zenoh session, Modbus server, IO board)."""

    name: str = "link"

    @abstractmethod
    def publish(self, topic: str, payload: dict[str, Any] | bytes,
                attachment: dict[str, Any] | None = None) -> bool:
        """Send one message. True when the transport accepted it (for reliable topics the bus
        marks the event delivered to this link); False when the link is down. Never raises for
        a link failure."""

    def connected(self) -> bool:
        return True

    def start(self, services: UnitServices) -> None:
        """Open the connection and start answering requests with ``services``."""

    @abstractmethod
    def stop(self) -> None:
        """Close everything; idempotent; must not hang."""
