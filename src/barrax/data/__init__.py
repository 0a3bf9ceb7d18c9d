"""Replay buffers, transition collection, and offline datasets (Minari / D4RL storage and safety relabelling)."""

from . import offline, relabel, replay
from .collect import collect_dataset, collect_episodes, collect_gym, load_policy
from .offline import check_arrays, concat, data_dir, load, save
from .relabel import discounted_returns, ends_in_terminal, zero_one
from .replay import Replay

__all__ = [
    "Replay",
    "check_arrays",
    "collect_dataset",
    "collect_episodes",
    "collect_gym",
    "concat",
    "data_dir",
    "discounted_returns",
    "ends_in_terminal",
    "load",
    "load_policy",
    "offline",
    "relabel",
    "replay",
    "save",
    "zero_one",
]
