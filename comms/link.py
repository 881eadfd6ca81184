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
from typing import Any, Callable, Protocol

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
    epoch: Any = None
    """The connection's epoch: it changes whenever the transport may have lost messages it had
    accepted (a dropped session). The bus then resends what this link accepted in the last
    ``resend_window_s``. A link whose transport never loses accepted messages leaves it None."""
    on_reconnect: Callable[[], None] | None = None
    """Set by the bus: the link calls it (from its own thread) when it is back after being down,
    so what it missed is sent at once instead of on the next publish or tick."""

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
