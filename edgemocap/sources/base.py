"""The `DepthSource` interface and `open_source(spec)`.

A source is a context manager: `open()` connects (raising `SourceError` / `MissingExtraError`
with a message a user can act on), `frames()` yields `DepthFrame`s until the stream ends or
`request_stop()` is called, `close()` releases the device. `intrinsics` is known after `open()`
(for some devices only after the first frame). `live` tells whether frames arrive on the
device's clock (a camera: stale frames may be dropped) or on demand (a replay as fast as
possible: the consumer sets the pace, nothing is dropped).
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Iterator
from typing import Self

from edgemocap.errors import ConfigError, SourceError
from edgemocap.frames import CameraIntrinsics, DepthFrame

SOURCE_SCHEMES = {
    "replay": "replay:DIR (a recording folder)",
    "depthai": "depthai[:DEVICE_ID] (Luxonis OAK, stereo depth; id or IP optional)",
    "openni": "openni[:URI or FILE.oni] (OpenNI2 camera, e.g. Asus Xtion, or a .oni file)",
}


class DepthSource(ABC):
    """Base of every depth source (see the module docstring)."""

    name: str = "source"
    live: bool = True

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._intrinsics: CameraIntrinsics | None = None
        self.fps: float | None = None

    @property
    def intrinsics(self) -> CameraIntrinsics | None:
        return self._intrinsics

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def frames(self) -> Iterator[DepthFrame]: ...

    @abstractmethod
    def close(self) -> None: ...

    def request_stop(self) -> None:
        """Ask `frames()` to return soon; safe to call from another thread."""
        self._stop.set()

    @property
    def stop_requested(self) -> bool:
        return self._stop.is_set()

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"


def parse_source_spec(spec: str) -> tuple[str, str]:
    """'replay:DIR' -> ('replay', 'DIR'); 'depthai' -> ('depthai', ''). Unknown -> SourceError."""
    if not isinstance(spec, str) or not spec.strip():
        raise SourceError(_unknown_message(spec))
    scheme, _, rest = spec.strip().partition(":")
    scheme = scheme.lower()
    if scheme not in SOURCE_SCHEMES:
        raise SourceError(_unknown_message(spec))
    if scheme == "replay" and not rest:
        raise SourceError("replay needs a folder: replay:DIR")
    return scheme, rest


def _unknown_message(spec) -> str:
    valid = "; ".join(SOURCE_SCHEMES.values())
    return f"unknown source {spec!r}; valid sources: {valid}"


def open_source(spec: str, **options) -> DepthSource:
    """Build (not yet open) the source named by `spec`; options go to its constructor.

    Options a source does not take are a `ConfigError` naming them.
    """
    scheme, rest = parse_source_spec(spec)
    if scheme == "replay":
        from edgemocap.sources.replay import ReplaySource as cls

        args = (rest,)
    elif scheme == "depthai":
        from edgemocap.sources.depthai_source import DepthAISource as cls

        args = (rest or None,)
    else:
        from edgemocap.sources.openni_source import OpenNISource as cls

        args = (rest or None,)
    accepted = getattr(cls, "OPTIONS", ())
    unknown = sorted(set(options) - set(accepted))
    if unknown:
        raise ConfigError(f"source {scheme!r} does not take option(s) {', '.join(unknown)} "
                          f"(valid: {', '.join(accepted) or 'none'})")
    return cls(*args, **options)
