"""The `PoseSink` base class."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Self

from edgemocap.frames import PoseResult


class PoseSink(ABC):
    """open() -> write(result) per frame -> close(). `frames` counts results written,
    `faults` problems the sink handled itself (e.g. a stream client that went away)."""

    name: str = "sink"

    def __init__(self) -> None:
        self.frames = 0
        self.faults = 0

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def write(self, result: PoseResult) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
