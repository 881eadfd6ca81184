"""The unit's frame sources, one per file: base.py (status, queue, capture thread), backoff.py,
replay.py (a recording), opencv.py (RTSP / V4L2 / file), depthai.py (the OAK camera).
``make_source`` builds the one a ``[source]`` config section asks for."""
from __future__ import annotations

from typing import Any, Callable

from .base import Source
from .opencv import OpenCVSource
from .replay import ReplaySource


def make_source(section: Any, dai_factory: Callable[[], Any] | None = None,
                **kwargs: Any) -> Source:
    """The source a ``[source]`` config section (pipeline.unit_config.SourceSection) asks for.
    ``dai_factory`` supplies the depthai module (tests pass a fake); extra keyword arguments go
    to the source's constructor (backoff, clock, queue_size, ...)."""
    kind = section.kind
    if kind == "replay":
        if not section.uri:
            raise ValueError("[source] kind = \"replay\" needs uri = the recording folder")
        return ReplaySource(section.uri, realtime=section.realtime, loop=section.loop, **kwargs)
    if kind == "opencv":
        if not section.uri:
            raise ValueError("[source] kind = \"opencv\" needs uri = an RTSP URL, device or file")
        return OpenCVSource(section.uri, fps=section.fps, width=section.width,
                            height=section.height, realtime=section.realtime, loop=section.loop,
                            **kwargs)
    if kind == "depthai":
        from .depthai import DepthAISource
        return DepthAISource(device=section.uri or None, size=(section.width, section.height),
                             fps=section.fps, dai_factory=dai_factory, **kwargs)
    raise ValueError(f"unknown source kind {kind!r}")
