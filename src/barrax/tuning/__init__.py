"""What each method is set to on the shipped systems: data, not method code.

Method code reads these tables by system id and never names a system itself (tests/test_layout.py checks it); a
system not named here, e.g. a user's own, gets the method's generic defaults (docs/your-own-system.md). Each table's
docstring says why its values are what they are, or where the reasons are written down.
"""

from . import baselines, crabs, kernel, soft_barrier, svf_offline, svf_online

__all__ = ["baselines", "crabs", "kernel", "soft_barrier", "svf_offline", "svf_online"]
