"""Replay buffers and transition collection."""

from . import replay
from .collect import collect_gym
from .replay import Replay

__all__ = ["Replay", "collect_gym", "replay"]
