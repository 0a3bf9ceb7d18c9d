"""Online SVF (`barrax.svf.online`) on the shipped systems."""

DEFAULT_ENV = "cartpole-balance"
"""The system of `SvfConfig()`: CartPole, the paper's."""
