"""The one exception type barrax raises for bad input."""


class BarraxError(ValueError):
    """Bad input: an unknown name, a malformed config, a corrupt file, or NaN from dynamics.

    The message names the bad value and what is allowed; the CLI prints it on one line and exits non-zero.
    """


def unknown(kind: str, value: object, allowed) -> BarraxError:
    """An error for an unknown `kind` named `value`, listing what is allowed."""
    return BarraxError(f"unknown {kind} {value!r}; allowed: {', '.join(sorted(map(str, allowed)))}")
