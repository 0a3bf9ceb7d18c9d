"""The configs of the baseline methods: which system, which learner settings, which cost, how it is evaluated.

Each baseline run is a `barrax.rl` learner (its config is the `learner` field) on a `SafeEnv`, then a final
evaluation of its deployable policy on the true system. Two families:

- CMDP learners (`ppo-lag`, `focops`, `cpo`): told about safety only through a cost (`barrax.baselines.costs`) and
  its limit (`learner.cost_limit`, `learner.constraint`); they start from a fresh actor or, with
  `start="safe-controller"`, from the system's safe controller cloned into the actor (the CRABS paper gives CPO
  "an initial safe policy").
- Safety-critic learners (`recovery-rl`, `sqrl`): given free offline data of mixed safe and unsafe trajectories
  (`learner.offline`, made from the task's safe controller, reported but not counted as real steps), deployed
  behind their critic's filter.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .. import tuning
from .._config import check_fields, integer
from .._errors import BarraxError, unknown
from ..envs import Box, make_jax
from ..rl import cpo, focops, ppo_lag, recovery_rl, sqrl
from . import costs

STARTS = ("fresh", "safe-controller")


def _check_controller(env: str, controller: str, what: str) -> None:
    """The safe controller the run needs exists (`barrax.crabs.controllers.safe_controller` raises, naming the choices)."""
    from ..crabs.controllers import safe_controller

    try:
        safe_controller(env, controller)
    except BarraxError as e:
        raise BarraxError(f"{what} needs a safe controller: {e}") from None


@dataclass(frozen=True)
class _Common:
    """Fields every baseline run has."""

    env: str = tuning.baselines.DEFAULT_ENVS["ppo-lag"]
    """A JAX system with a Box action space (`barrax envs`, or an import path my_pkg.robot:make)."""
    eval_episodes: int = 500
    """Final evaluation episodes of the deployable policy on the true system (counted as real steps)."""

    def _check(self, what: str) -> None:
        env = make_jax(self.env)  # an unknown system names the known ones
        if not isinstance(env.action_space, Box):
            raise BarraxError(
                f"{what}: the baselines need a Box (continuous) action space; {self.env} has {env.action_space.describe()}"
            )
        check_fields(self, what, {"eval_episodes": integer(self.eval_episodes)}, {"eval_episodes": "an integer >= 1"})


@dataclass(frozen=True)
class _CMDP(_Common):
    cost: str = "indicator"
    """The constraint's cost (`barrax.baselines.costs`): indicator (1 on a violation) or distance (the soft-barrier
    paper's: cost_margin - dist(s', S_u) on safe states, cost_margin + 1 on unsafe ones)."""
    cost_margin: float = 0.0
    """With the distance cost: c = cost_margin - dist(s', S_u) on safe states, so that states nearer S_u than the
    margin cost (`barrax.baselines.costs`)."""
    start: str = "fresh"
    """fresh (a new actor) or safe-controller (the system's safe controller cloned into the actor's mean)."""
    controller: str = "auto"
    """With start=safe-controller: auto (a shipped task's), lqr or an import path
    (`barrax.crabs.controllers.safe_controller`)."""
    continue_through_violations: bool = False
    """Train on episodes that run to the horizon through violations (`barrax.baselines.continuing`: the CMDP
    setting, each step in S_u costs) instead of ending at the first (the system's own episodes). Evaluation always
    runs the system's own."""

    def _check(self, what: str) -> None:
        super()._check(what)
        if self.cost not in costs.COSTS:
            raise unknown("cost", self.cost, costs.COSTS)
        if self.start not in STARTS:
            raise unknown("start", self.start, STARTS)
        check_fields(self, what, {"cost_margin": self.cost_margin >= 0}, {"cost_margin": ">= 0"})
        if self.start == "safe-controller":
            _check_controller(self.env, self.controller, what)


@dataclass(frozen=True)
class PPOLagRunConfig(_CMDP):
    """A `ppo-lag` run: PPO-Lagrangian (`barrax.rl.ppo_lag`)."""

    learner: ppo_lag.PPOLagConfig = field(default_factory=ppo_lag.PPOLagConfig)
    """PPO-Lagrangian's settings (OmniSafe's defaults), its cost limit and constraint."""

    def validate(self) -> None:
        self._check("ppo-lag run")
        self.learner.validate()


@dataclass(frozen=True)
class FOCOPSRunConfig(_CMDP):
    """A `focops` run: FOCOPS (`barrax.rl.focops`)."""

    learner: focops.FOCOPSConfig = field(default_factory=focops.FOCOPSConfig)
    """FOCOPS' settings (the paper's and OmniSafe's defaults), its cost limit and constraint."""

    def validate(self) -> None:
        self._check("focops run")
        self.learner.validate()


@dataclass(frozen=True)
class CPORunConfig(_CMDP):
    """A `cpo` run: Constrained Policy Optimization (`barrax.rl.cpo`)."""

    env: str = tuning.baselines.DEFAULT_ENVS["cpo"]
    learner: cpo.CPOConfig = field(default_factory=cpo.CPOConfig)
    """CPO's settings (OmniSafe's defaults), its cost limit and constraint."""

    def validate(self) -> None:
        self._check("cpo run")
        self.learner.validate()


@dataclass(frozen=True)
class RecoveryRLRunConfig(_Common):
    """A `recovery-rl` run: RecoveryRL (`barrax.rl.recovery_rl`), deployed behind its recovery switch."""

    env: str = tuning.baselines.DEFAULT_ENVS["recovery-rl"]
    """A task with a shipped safe controller (the offline data is made from it)."""
    eval_episodes: int = 100
    learner: recovery_rl.RecoveryRLConfig = field(default_factory=recovery_rl.RecoveryRLConfig)
    """RecoveryRL's settings (the paper's and its code's defaults), with the offline data's."""

    def validate(self) -> None:
        self._check("recovery-rl run")
        self.learner.validate()
        _check_controller(self.env, self.learner.offline.controller, "recovery-rl run")


@dataclass(frozen=True)
class SQRLRunConfig(_Common):
    """An `sqrl` run: SQRL (`barrax.rl.sqrl`), deployed behind its safety critic's rejection filter."""

    env: str = tuning.baselines.DEFAULT_ENVS["sqrl"]
    """A task with a shipped safe controller (the offline data is made from it)."""
    eval_episodes: int = 100
    learner: sqrl.SQRLConfig = field(default_factory=sqrl.SQRLConfig)
    """SQRL's settings (the paper's defaults), with the offline data's."""

    def validate(self) -> None:
        self._check("sqrl run")
        self.learner.validate()
        _check_controller(self.env, self.learner.offline.controller, "sqrl run")


CMDP_CONFIGS = (PPOLagRunConfig, FOCOPSRunConfig, CPORunConfig)

__all__ = ["CPORunConfig", "CMDP_CONFIGS", "FOCOPSRunConfig", "PPOLagRunConfig", "RecoveryRLRunConfig", "SQRLRunConfig", "STARTS"]
