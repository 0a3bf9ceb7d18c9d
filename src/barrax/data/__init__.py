"""Replay buffers and datasets."""

from . import replay
from .replay import Replay

__all__ = ["Replay", "replay"]
