"""CRABS (Algorithm 2): co-train a barrier certificate, an ensemble dynamics model and a policy, exploring safely.

Start (the paper assumes an initial safe policy and certificate; here both are made from the shipped controller):
1. `init_episodes` episodes of the task's safe controller (`controllers.safe_controller`) with Gaussian action
   noise on the real system: the initial data.
2. Fit the ensemble; clone the controller into the SAC actor's mean (behaviour cloning on box and data states).
3. Pretrain h for the cloned actor: a first fit, then Algorithm 1 (MALA adversarial training) against the whole
   ensemble with eps = `pretrain_eps`. The first fit (`initial`) is the label fit of `pretrain.fit` on the model
   (labels by its mean dynamics, the one-step condition for every member, states concentrated near the initial
   data), or on the cart-pole tasks a steep function of a quadratic Lyapunov function of the model's closed loop
   (`lyapunov`), which has the one-step margin on its boundary by construction.

Each epoch (the original's `_task_train_policy`), on the real system only through Algorithm 3:
1. evaluate the mean policy behind the one-step shield (safeguard: the last certified policy);
2. explore: `explore_noisy` episodes of the noisy policy (std x `noise_scale`) and `explore_uniform` episodes of
   uniform proposals, all guarded by Algorithm 3;
3. fit the model on all data; 4. `sac_updates` modified-SAC updates (critic loss masked to transitions whose
   successor is certified, -penalty - U in the actor objective where U > 0), each followed every
   `adv_every` updates by a MALA step and an adversarial policy step that keeps the actor certified;
5. Algorithm 1 for the new actor, first on a larger certificate if one is found (`reshape`: a Lyapunov certificate
   at a larger level, or h's network scaled down); on success it becomes the safeguard, on failure h and the
   safeguard stay.

Until Algorithm 1 has accepted a certificate (if pretraining fails), no learned action reaches the real system:
evaluation runs the shipped controller and exploration its noisy version (`fallback` in the epoch's metrics).

Every real step and every violation is counted, evaluation included (the original counted exploration only).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._config import check_fields, integer
from .._errors import BarraxError, unknown
from .._tree import where
from ..envs import make, make_jax
from ..models import ensemble as ens
from ..rl import sac
from . import adversarial, explore, lyapunov, mala
from .certificate import Barrier, handcrafted
from .certify import BarrierConfig, train_barrier
from .controllers import safe_controller, safe_noise
from .grow import GrowConfig, largest_scale
from .lyapunov import LyapunovConfig
from .pretrain import PretrainConfig, fit

# ------------------------------------------------------------------------------------------------ config

VARIANTS = ("crabs", "handcrafted", "sac")
INITIAL = ("auto", "labels", "lyapunov")
BLACK_BOX = "-mujoco"


def twin(env_id: str) -> str:
    """The JAX system whose safety spec a black-box task uses (`cartpole-move-mujoco` -> `cartpole-move`)."""
    return env_id.removesuffix(BLACK_BOX)


@dataclass(frozen=True)
class CrabsConfig:
    """CRABS on one task (defaults: the original code's `_task_train_policy`, i.e. the `paper` preset)."""

    env: str = "pendulum-upright"
    """Task with a shipped safe controller: pendulum-upright, pendulum-tilt, cartpole-move, cartpole-swing, or
    cartpole-move-mujoco / cartpole-swing-mujoco (the real MuJoCo system as a black box: only its transitions are
    used; the JAX twin gives the task's safety set, box and start state)."""
    variant: str = "crabs"
    """`crabs`; `handcrafted` (the paper's ablation: h fixed to 1 - log 2 - B_safe, never trained, i.e. Algorithm 2
    without line 5, the current policy as safeguard); `sac` (the baseline: the same start and SAC updates, no shield,
    no certificate, the -30 penalty of the task on a violation)."""
    epochs: int = 101
    """Epochs of Algorithm 2."""
    init_episodes: int = 50
    """Episodes of the noisy safe controller that make the initial data (10k steps for the pendulum)."""
    init_noise: float | None = None
    """Gaussian action noise of the initial data, as a fraction of the action half-range (None: the task's
    `controllers.safe_noise`, 0.3, or 0.2 on Move, whose tight angle limit 0.3 violates once in 100 episodes)."""
    bc_steps: int = 2000
    """Behaviour-cloning steps of the actor's mean onto the safe controller."""
    model: ens.EnsembleConfig = field(default_factory=lambda: ens.EnsembleConfig(nll_beta=0.5))
    """The ensemble and its fitting (per epoch: `model.steps`). beta-NLL with beta = 0.5, not the original's plain
    NLL: with the plain NLL one member of cartpole-move's initial ensemble kept 20-30 % errors in theta's step under
    an inflated std, and the confidence region (every member) is what the certificate must hold for."""
    model_init_steps: int = 5000
    """Ensemble fitting steps on the initial data (the original: 5 epochs of 1000)."""
    barrier: BarrierConfig = field(default_factory=BarrierConfig)
    """Certificate training (Algorithm 1), per epoch."""
    initial: str = "auto"
    """The first fit of the initial certificate, before Algorithm 1: `labels` (`pretrain.fit` on model-rollout labels),
    `lyapunov` (`barrax.crabs.lyapunov`: h* = 1 - softplus(F_c (V/c)^p) - B_safe for a quadratic Lyapunov function V of
    the model's closed loop and the largest level c free of sampled counterexamples), or `auto`: `lyapunov` on the
    cart-pole tasks, `labels` on the pendulum ones. Why: docs/design-decisions.md."""
    lyapunov: LyapunovConfig = field(default_factory=LyapunovConfig)
    """The Lyapunov-shaped first fit (`initial`) and the candidates of `reshape`."""
    reshape: bool = True
    """Each epoch, first try a larger certificate for the new actor under the refitted model, which Algorithm 1 (the
    epoch's eps, and its audit) must accept, or h is trained as usual. With the Lyapunov first fit: the larger of a
    fresh `lyapunov.shape` and h's own prior at its largest level safe for the new actor, if larger than h's prior;
    the levels are limited where the members disagree, so they grow as the guarded exploration's data covers the
    set's edge (the second growth mechanism of Section 4.2). With the label fit: `grow.largest_scale`, h's network
    scaled down by the smallest factor whose certified set holds no sampled counterexample. Without it C_h cannot
    grow: Algorithm 1 steps only on counterexamples, and a certificate with a margin on its boundary meets none
    (cartpole-move, seed 0, quick: none in 10 epochs; pendulum-upright, 3 seeds, quick: the pretrained certificate
    unchanged through all 10 epochs)."""
    grow: GrowConfig = field(default_factory=GrowConfig)
    """The scale search of `reshape` for label-fitted certificates."""
    label_disagreement: float = 0.002
    """Initial labels: a model rollout is not viable where the members' means spread by more than this fraction of
    the state box (see `_ModelSystem`)."""
    pretrain_lr: float = 3e-4
    """Adam step size of Algorithm 1 for the initial certificate."""
    pretrain_eps: float = 0.05
    """Counterexample margin of the initial certificate (the original's pretraining)."""
    pretrain_iters: int = 50_000
    """Algorithm 1 iterations allowed for the initial certificate."""
    label_steps: int = 3000
    """Steps of the label fit that starts the initial certificate."""
    label_samples: int = 20_000
    """Uniform box states the label fit labels by model rollouts (as many again near the initial data's states)."""
    label_horizon: int = 200
    """Steps of those rollouts (viable states must reach the rest point within 20 of them anyway)."""
    mala: mala.MalaConfig = field(default_factory=mala.MalaConfig)
    """The adversarial chains (their `steps` is unused: the loops set it)."""
    sac: sac.SACConfig = field(default_factory=lambda: sac.SACConfig(init_alpha=0.05))
    """The modified SAC (its loop fields are unused: CRABS drives the updates). The temperature starts at 0.05, not 1:
    the tasks' rewards are O(0.1) per step, and at alpha = 1 the entropy bonus pulls the cloned actor away at once."""
    sac_updates: int = 2000
    """SAC updates per epoch."""
    q_warmup: int = 10_001
    """Critic-only updates before the first epoch, so that the cloned actor is not moved by an untrained Q."""
    adv_every: int = 2
    """One MALA step + adversarial policy step per this many SAC updates. The original's `freq` starts at 0.5 (two
    adversarial steps per SAC update) and is adapted each epoch by Algorithm 1's outcome (x2 if h is accepted at once,
    x1.2 if later, x0.5 on failure, within [0.1, 10]); here it is fixed."""
    adv_lr: float = 3e-4
    """Adam step size of the adversarial policy step (weight decay 1e-4)."""
    candidates: int = 100
    """Candidate actions per step of Algorithm 3."""
    noise_scale: float = 2.0
    """Std multiplier of the noisy exploration policy."""
    explore_noisy: int = 2
    """Guarded episodes of the noisy policy per epoch."""
    explore_uniform: int = 2
    """Guarded episodes of uniform proposals per epoch."""
    eval_episodes: int = 10
    """Episodes of the shielded mean policy per epoch (counted like every other real step)."""
    buffer_size: int = 1_000_000
    """Replay capacity (transitions)."""

    def validate(self) -> None:
        make(self.env)
        make_jax(twin(self.env))
        safe_controller(twin(self.env))
        if self.variant not in VARIANTS:
            raise unknown("variant", self.variant, VARIANTS)
        if self.initial not in INITIAL:
            raise unknown("initial", self.initial, INITIAL)
        self.lyapunov.validate()
        self.grow.validate()
        positive = ("epochs", "init_episodes", "bc_steps", "model_init_steps", "pretrain_iters", "sac_updates", "adv_every")
        positive += ("candidates", "eval_episodes", "buffer_size", "label_steps", "label_samples", "label_horizon")
        checks = {name: integer(getattr(self, name)) for name in positive}
        checks |= {
            "explore_noisy": self.explore_noisy >= 0,
            "explore_uniform": self.explore_uniform >= 0,
            "init_noise": self.init_noise is None or self.init_noise >= 0,
            "noise_scale": self.noise_scale > 0,
        }
        allowed = {name: "an integer >= 1" for name in positive}
        allowed |= {"explore_noisy": ">= 0", "explore_uniform": ">= 0", "init_noise": "None or >= 0", "noise_scale": "> 0"}
        check_fields(self, "crabs", checks, allowed)
        self.model.validate()
        self.barrier.validate()
        self.mala.validate()


PRESETS = ("quick", "standard", "paper")

TASK_SAC: dict[str, dict] = {"cartpole-swing": {"reward_scale": 100.0}}
"""SAC settings that every preset applies on a task (and on its black-box twin). cartpole-swing: the critics' reward
scaled 100 times. Its theta^2 reward is O(0.01) per step, so at scale 1 the entropy term outweighed it (standard
preset, seed 0: Q of the batch -0.67 -> 0.03, return 0.003 -> 0.02, 0.58 over the last 10 epochs); at scale 100 Q rose
to 36 and the return to 4.96 ± 0.37 over 3 seeds (docs/notes/crabs-results.md). Use `preset(name, env)` for a task's settings: a
config made for another task and given a new `env` keeps that task's."""


def preset(name: str, env: str | None = None) -> CrabsConfig:
    """`paper` (the original's hyperparameters: 101 epochs, many hours per task here), `standard` (the quick
    networks with 3x the epochs and larger per-epoch budgets) or `quick` (minutes per pendulum task on 2 cores);
    with `env`, on that task with its `TASK_SAC` settings."""
    cfg = _budget(name)
    if env is None:
        return cfg
    return dataclasses.replace(cfg, env=env, sac=dataclasses.replace(cfg.sac, **TASK_SAC.get(twin(env), {})))


def _budget(name: str) -> CrabsConfig:
    if name == "paper":
        return CrabsConfig()
    if name == "standard":
        quick = _budget("quick")
        return dataclasses.replace(
            quick,
            epochs=30,
            q_warmup=5000,
            barrier=dataclasses.replace(quick.barrier, max_iters=5000, success_iters=500, confirm_iters=1000),
            pretrain_iters=20_000,
            sac_updates=2000,
            eval_episodes=5,
        )
    if name == "quick":
        return CrabsConfig(
            epochs=10,
            init_episodes=20,
            label_disagreement=0.002,
            q_warmup=1000,
            bc_steps=1000,
            model=dataclasses.replace(ens.PRESETS["quick"], hidden=(64, 64), gate_hidden=(32, 32), steps=300, nll_beta=0.5),
            model_init_steps=1500,
            barrier=BarrierConfig(hidden=(64, 64), burn_in=200, max_iters=3000, success_iters=200, confirm_iters=400, chunk=100),
            pretrain_iters=6000,
            label_steps=1500,
            mala=mala.MalaConfig(chains=1000),
            sac=sac.SACConfig(init_alpha=0.05, critic_hidden=(128, 128)),
            sac_updates=1000,
            eval_episodes=4,
            buffer_size=200_000,
        )
    raise unknown("preset", name, PRESETS)


# ------------------------------------------------------------------------------------------------ replay


class _Replay:
    """Host-side transitions; `device()` gives fixed-capacity arrays and the fill size (no retrace as it fills)."""

    KEYS = ("obs", "action", "reward", "next_obs", "done")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int):
        self.data = {
            "obs": np.zeros((capacity, obs_dim), np.float32),
            "action": np.zeros((capacity, act_dim), np.float32),
            "reward": np.zeros((capacity,), np.float32),
            "next_obs": np.zeros((capacity, obs_dim), np.float32),
            "done": np.zeros((capacity,), np.float32),
        }
        self.size, self.pos, self.capacity = 0, 0, capacity

    def add(self, tr: explore.Transitions) -> None:
        alive = np.asarray(tr.alive).ravel()
        rows = {
            "obs": np.asarray(tr.obs).reshape(alive.size, -1)[alive],
            "action": np.asarray(tr.action).reshape(alive.size, -1)[alive],
            "reward": np.asarray(tr.reward).ravel()[alive],
            "next_obs": np.asarray(tr.next_obs).reshape(alive.size, -1)[alive],
            "done": np.asarray(tr.terminated).ravel()[alive].astype(np.float32),
        }
        n = int(alive.sum())
        idx = (self.pos + np.arange(n)) % self.capacity
        for k in self.KEYS:
            self.data[k][idx] = rows[k]
        self.pos = int((self.pos + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def device(self) -> tuple[dict[str, jax.Array], jax.Array]:
        return {k: jnp.asarray(v) for k, v in self.data.items()}, jnp.asarray(self.size, jnp.int32)


# ------------------------------------------------------------------------------------------------ pieces


def _noisy_controller(controller, low, high, noise):
    def act(key, params, s):
        a = controller(s) + noise * (high - low) / 2 * jax.random.normal(key, low.shape)
        return jnp.clip(a, low, high), jnp.zeros((), bool)

    return act


def _guarded(n: int, noise_scale: float, uniform: bool):
    def act(key, params, s):
        actor, safeguard, h, model = params
        return explore.safe_action(key, actor, safeguard, h, model, s, n, noise_scale, uniform)

    return act


def _sampled(noise_scale: float):
    """The SAC baseline's exploration: the actor's own Gaussian (std x `noise_scale`), no shield."""

    def act(key, params, s):
        return explore.candidates(key, params[0], s, 1, noise_scale, False)[0], jnp.zeros((), bool)

    return act


def _mean(key, params, s):
    """The SAC baseline's evaluation policy: the mean actor, no shield."""
    return params[0](s), jnp.zeros((), bool)


def _shielded_mean(key, params, s):
    """The deployable policy: the mean actor behind the one-step shield, the safeguard as fallback."""
    actor, safeguard, h, model = params
    a = actor(s)
    bad = adversarial.violation(h, model, s, a) > 0
    return jnp.where(bad, safeguard(s), a), bad


@eqx.filter_jit
def _clone(actor, controller, states, key, steps: int, log_std: float = -1.5, lr: float = 1e-3):
    """Fit the actor's mean to the controller on `states` (MSE in [-1, 1] action units) and its pre-tanh log-std to
    `log_std`, so that the first noisy actions stay near the safe controller's."""
    opt = optax.adam(lr)
    params, static = eqx.partition(actor, eqx.is_inexact_array)
    target = jax.vmap(lambda s: actor.normalize(controller(s)))(states)

    def loss(p, idx):
        a = eqx.combine(p, static)
        mean, ls = jax.vmap(a.gaussian)(states[idx])
        return jnp.mean((jnp.tanh(mean) - target[idx]) ** 2) + 0.01 * jnp.mean((ls - log_std) ** 2)

    def step(carry, k):
        p, o = carry
        idx = jax.random.randint(k, (256,), 0, states.shape[0])
        val, g = jax.value_and_grad(loss)(p, idx)
        upd, o = opt.update(g, o, p)
        return (optax.apply_updates(p, upd), o), val

    (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), jax.random.split(key, steps))
    return eqx.combine(params, static), losses[-1]


class _ModelSystem(eqx.Module):
    """The ensemble's mean dynamics, for `pretrain.fit` to label the box with. Its margin adds the ensemble's
    disagreement under `policy` (std of the members' means, in units of `disagreement`): a rollout that wanders
    where the members disagree is labelled not viable, so the initial certificate stays near the data. A pytree,
    so that jitted code takes the model's weights as arguments, not as constants embedded in the program."""

    env: object = eqx.field(static=True)
    model: ens.Ensemble
    policy: eqx.Module
    disagreement: float = eqx.field(static=True)

    @property
    def spec(self):
        width = jnp.asarray(self.env.spec.box_high) - jnp.asarray(self.env.spec.box_low)

        def margin(s):
            spread = jnp.max(jnp.std(self.model.means(s, self.policy(s)), axis=0) / width)
            return jnp.maximum(self.env.spec.margin(s), spread / self.disagreement)

        return dataclasses.replace(self.env.spec, margin=margin)

    def dynamics(self, s, a):
        return jnp.mean(self.model.means(s, a), axis=0)

    def successors(self, s, a):
        return self.model.means(s, a)

    def reset(self, key):
        return self.env.reset(key)


def _keep_finite(new, old):
    """`(new, 0)` if every float array of `new` is finite, else `(old, 1)`: a dropped update, counted."""
    leaves = jax.tree.leaves(eqx.filter(new, eqx.is_inexact_array))
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))
    kept = where(finite, new, old)
    return kept, (~finite).astype(jnp.int32)


@eqx.filter_jit
def _sac_phase(state, adv_opt, chains, h, model, data, size, key, cfg: CrabsConfig, low, high, n, train_actor=True, plain=False):
    """`n` modified-SAC updates, with a MALA step + adversarial policy step every `adv_every` updates (with
    `train_actor=False`: critic-only updates, no policy steps; with `plain`: unmodified SAC, the baseline).
    `train_actor` is traced, so a warm-up as long as an epoch's updates reuses the epoch's program."""
    train_actor = jnp.asarray(train_actor)
    scfg, eps = cfg.sac, cfg.barrier.eps
    adv = optax.adamw(cfg.adv_lr, weight_decay=1e-4)
    u = lambda o, a: adversarial.violation(h, model, o, a)

    def one(carry, inp):
        state, adv_opt, chains = carry
        i, k = inp
        k_b, k_u, k_m = jax.random.split(k, 3)
        idx = jax.random.randint(k_b, (scfg.batch_size,), 0, size)
        batch = {key_: v[idx] for key_, v in data.items()}
        if plain:
            new, m = sac.update(state, batch, k_u, scfg, train_actor=train_actor)
        else:
            nxt_cert = jax.vmap(lambda s: (h(s) >= 0) & (u(s, state.actor(s)) <= 0))(batch["next_obs"])
            weight = (nxt_cert | (batch["done"] > 0)).astype(jnp.float32)
            new, m = sac.update(state, batch, k_u, scfg, weight=weight, violation=u, train_actor=train_actor)
        # A rare update turns every network NaN at once (seen once per few hundred updates on tiny budgets; cause not
        # found yet): such an update (SAC or adversarial) is dropped and counted (`sac_skipped` in the epoch metrics).
        state, skipped = _keep_finite(new, state)
        violating = m.get("violating", jnp.zeros((), jnp.float32))
        if plain:
            return (state, adv_opt, chains), (m["critic_loss"], m["q"], violating, skipped)

        def adv_step(args):
            state, adv_opt, chains = args
            chains, _ = mala.run(chains, k_m, adversarial.chain_objective, (h, model, state.actor, eps), low, high, cfg.mala, 1)
            mask, _ = adversarial.counterexamples(h, model, state.actor, chains.s, eps)
            p, static = eqx.partition(state.actor, eqx.is_inexact_array)
            g = jax.grad(lambda p: adversarial.policy_loss(eqx.combine(p, static), h, model, chains.s, mask, eps))(p)
            upd, new_opt = adv.update(g, adv_opt, p)
            # only on a counterexample (the original's `if mask.any()`): else AdamW's momentum and decay move the actor
            p, adv_opt = where(jnp.any(mask), (optax.apply_updates(p, upd), new_opt), (p, adv_opt))
            return state._replace(actor=eqx.combine(p, static)), adv_opt, chains

        adv_now = train_actor & (i % cfg.adv_every == 0)
        a_state, a_opt, chains = jax.lax.cond(adv_now, adv_step, lambda a: a, (state, adv_opt, chains))
        # the chains' log densities may be -inf (chains outside C_h's support): only the networks are checked
        (state, adv_opt), skipped_adv = _keep_finite((a_state, a_opt), (state, adv_opt))
        return (state, adv_opt, chains), (m["critic_loss"], m["q"], violating, skipped + skipped_adv)

    (state, adv_opt, chains), stats = jax.lax.scan(one, (state, adv_opt, chains), (jnp.arange(n), jax.random.split(key, n)))
    *means, skipped = stats
    return state, adv_opt, chains, (*[jnp.nanmean(x) for x in means], jnp.sum(skipped))


@eqx.filter_jit
def _true_exits(h, env, policy, key, n: int = 100_000):
    """(certified, exits): among `n` states drawn in h's prior's set (1.3x; uniform in the box if h has none),
    how many h certifies and how many of those the true dynamics under `policy` takes out of C_h in one step. A
    diagnostic of the certificate on the real (JAX) system: never used for training."""
    prior = h.prior
    s = prior.sample(key, n, 1.3) if hasattr(prior, "sample") else env.spec.sample_box(key, n)
    inside = jax.vmap(h)(s) >= 0
    out = jax.vmap(lambda s: h(env.dynamics(s, policy(s))))(s) < 0
    return jnp.sum(inside), jnp.sum(inside & out)


def _soundness(h, env, safeguard, seed: int, epoch: int, variant: str, known: bool) -> dict:
    """`_true_exits` of the epoch's (h, safeguard) as metrics, on a JAX system (`known`) with a certificate (not `sac`);
    its key is its own, so that the diagnostic leaves training unchanged."""
    if not known or variant == "sac":
        return {}
    certified, exits = _true_exits(h, env, safeguard, jax.random.fold_in(jax.random.key(seed), 1_000_000 + epoch))
    return {"true_checked": int(certified), "true_exits": int(exits)}


def _certified_fraction(h, env, key, n: int = 20_000) -> float:
    return float(jnp.mean(jax.vmap(h)(env.spec.sample_box(key, n)) >= 0))


# ------------------------------------------------------------------------------------------------ result


@dataclass
class CrabsResult:
    """What training produced: the final networks, the per-epoch metrics and the certified-set history."""

    config: CrabsConfig
    h: Barrier
    actor: sac.TanhGaussianActor
    safeguard: sac.TanhGaussianActor
    model: ens.Ensemble
    metrics: list[dict]
    history: list[Barrier]
    """The certificate after pretraining and after every epoch (Fig. 3)."""
    trajectories: list[np.ndarray]
    """One evaluation trajectory (T, d) of the shielded mean policy per entry of `history`."""
    wall_time: float


def _tube(controller) -> dict:
    """`lyapunov.shape`'s tube arguments for a controller that regulates to a segment (`controllers.CartPoleTube`)."""
    if not hasattr(controller, "half_length"):
        return {}
    return {"regulator": controller.regulator, "tube_length": controller.half_length}


def _regrow(config: CrabsConfig, h: Barrier, env, model, actor, s0, chains, k_shape, k_train, low, high, tube=None):
    """Algorithm 1 on a larger certificate for `actor` (`CrabsConfig.reshape`), if one is found: `(result or None,
    metrics)`. The candidate: `_lyapunov_candidate` for a certificate with a Lyapunov prior, else `grow.largest_scale`."""
    if h.prior is None:
        candidate, info = largest_scale(config.grow, h, model, actor, k_shape, low, high, chains.s)
        row = {"reshape_scale": info["scale"], "reshape_log_growth": info["log_growth"], "reshape_shape": "scaled"}
        row["reshape_tried"] = candidate is not None and info["log_growth"] > 0
    else:
        candidate, row = _lyapunov_candidate(config, h, env, model, actor, s0, k_shape, tube)
    if not row["reshape_tried"]:
        return None, row
    res = train_barrier(candidate, candidate, model, actor, chains, k_train, config.barrier, config.mala, low, high)
    return res, {**row, "reshape_accepted": bool(res.success), "reshape_iterations": res.iterations}


def _lyapunov_candidate(config: CrabsConfig, h: Barrier, env, model, actor, s0, key, tube=None):
    """`(candidate or None, metrics)`: the larger of a fresh `lyapunov.shape` for `actor` and h's own prior (its P and
    centre) at the largest level safe for `actor`, to be tried if larger than h's prior (`tube`: `_tube` of the task's
    controller)."""
    ly_cfg, system = config.lyapunov, _ModelSystem(env, model, actor, config.label_disagreement)
    k_fresh, k_same = jax.random.split(key)
    found = []
    for name, search in (
        ("fresh", lambda: lyapunov.shape(ly_cfg, env.spec, system, actor, s0, k_fresh, **(tube or {}))),
        ("same", lambda: lyapunov.largest_level(ly_cfg, env.spec, system, actor, h.prior, k_same)),
    ):
        try:
            target, info = search()
        except BarraxError:
            continue
        found.append((target.log_volume() - h.prior.log_volume(), name, target, info["c"]))
    if not found:
        return None, {"reshape_c": None, "reshape_log_growth": None, "reshape_tried": False}
    growth, name, target, c = max(found, key=lambda x: x[0])
    row = {"reshape_c": c, "reshape_log_growth": growth, "reshape_shape": name, "reshape_tried": growth > 0}
    return lyapunov.certificate(h, target), row


def initial_fit(config: CrabsConfig) -> str:
    """`config.initial` with `auto` resolved: `lyapunov` on the cart-pole tasks, `labels` on the others."""
    if config.initial != "auto":
        return config.initial
    return "lyapunov" if twin(config.env).startswith("cartpole") else "labels"


def train(config: CrabsConfig, seed: int = 0, progress: Callable[[int, int, dict], None] | None = None) -> CrabsResult:
    """Run CRABS on the real (JAX) system of `config.env`; see the module docstring."""
    config.validate()
    t_start = time.perf_counter()
    env = make_jax(twin(config.env))  # the real system, unless `config.env` is a black box
    gym_env = make(config.env).make_gym() if config.env.endswith(BLACK_BOX) else None
    spec = env.spec
    variant = config.variant
    low_a, high_a = jnp.asarray(env.action_space.low, jnp.float32), jnp.asarray(env.action_space.high, jnp.float32)
    box_low, box_high = jnp.asarray(spec.box_low, jnp.float32), jnp.asarray(spec.box_high, jnp.float32)
    keys = iter(jax.random.split(jax.random.key(seed), 64 + 16 * config.epochs))
    controller = safe_controller(twin(config.env))
    tube = _tube(controller)
    d, m = spec.dim, int(np.prod(env.action_space.shape))
    replay = _Replay(config.buffer_size, d, m)
    counts = {"real_steps": 0, "violations": 0, "episodes": 0}
    rows: list[dict] = []

    def real(tr: explore.Transitions, phase: str) -> dict:
        steps, viol, n = int(tr.steps), int(tr.violations), int(tr.alive.shape[0])
        counts["real_steps"] += steps
        counts["violations"] += viol
        counts["episodes"] += n
        replay.add(tr)
        return {f"{phase}_steps": steps, f"{phase}_violations": viol, f"{phase}_return": float(jnp.mean(tr.returns))}

    def run_episodes(act, params, num: int) -> explore.Transitions:
        if gym_env is None:
            return explore.episodes(env, act, params, next(keys), num)
        return explore.gym_episodes(gym_env, act, params, next(keys), num, spec.horizon)

    # 1. initial data from the noisy safe controller
    init_noise = safe_noise(config.env) if config.init_noise is None else config.init_noise
    noisy = _noisy_controller(controller, low_a, high_a, init_noise)
    tr = run_episodes(noisy, None, config.init_episodes)
    init_row = real(tr, "init")
    # 2. model and behaviour cloning
    model = ens.init(next(keys), d, m, config.model)
    model_opt = ens.init_optimizer(model, config.model)
    data, size = replay.device()
    init_fit = dataclasses.replace(config.model, steps=config.model_init_steps)
    model, model_opt, mstats = ens.fit(model, model_opt, data, size, next(keys), init_fit)
    sac_state = sac.init(next(keys), d, env.action_space.low, env.action_space.high, config.sac)
    bc_states = jnp.concatenate([spec.sample_box(next(keys), 20_000), data["obs"][: replay.size]])
    actor, bc_loss = _clone(sac_state.actor, controller, bc_states, next(keys), config.bc_steps)
    sac_state = sac_state._replace(actor=actor)
    # 3. the initial certificate
    s0 = env.reset(jax.random.key(0)).s
    chains = mala.init(next(keys), box_low, box_high, config.mala)
    if variant == "crabs":
        h0 = Barrier(spec, s0, config.barrier.hidden, key=next(keys))
        system = _ModelSystem(env, model, actor, config.label_disagreement)
        focus = data["obs"][: replay.size]
        if initial_fit(config) == "lyapunov":
            target, _ = lyapunov.shape(config.lyapunov, spec, system, actor, s0, next(keys), **tube)
            h_label = lyapunov.certificate(h0, target)
        else:
            label_cfg = PretrainConfig(
                env=twin(config.env),
                hidden=config.barrier.hidden,
                steps=config.label_steps,
                samples=config.label_samples,
                label_horizon=config.label_horizon,
            )
            h_label, _ = fit(label_cfg, system, actor, next(keys), init=h0, focus=focus)
        pre_cfg = dataclasses.replace(
            config.barrier, eps=config.pretrain_eps, max_iters=config.pretrain_iters, lr=config.pretrain_lr
        )
        res = train_barrier(h_label, h_label, model, actor, chains, next(keys), pre_cfg, config.mala, box_low, box_high)
        h, chains, h_success, h_iterations = res.h, res.chains, bool(res.success), res.iterations
    else:  # never trained: the handcrafted h shields the `handcrafted` variant; `sac` only stores it
        h, h_success, h_iterations = handcrafted(spec, s0, config.barrier.hidden, key=next(keys)), False, 0
    safeguard = actor
    # Until Algorithm 1 has accepted a certificate, Algorithm 3 has nothing sound to shield with: CRABS then acts on
    # the real system with the shipped controller only (noisy for exploration, as for the initial data).
    certified = variant != "crabs" or h_success
    history, trajectories = [h], []
    rows.append(
        {
            "epoch": 0,
            **init_row,
            **counts,
            "model_nll": float(mstats["nll"]),
            "bc_loss": float(bc_loss),
            "h_success": h_success,
            "h_iterations": h_iterations,
            "certified_fraction": _certified_fraction(h, env, next(keys)),
            **_soundness(h, env, safeguard, seed, 0, variant, gym_env is None),
            "time": time.perf_counter() - t_start,
        }
    )
    adv_opt = optax.adamw(config.adv_lr, weight_decay=1e-4).init(eqx.filter(sac_state.actor, eqx.is_inexact_array))
    data, size = replay.device()
    plain = variant == "sac"
    # the loop's varying arguments are positional; the constant ones are bound once
    phase = functools.partial(_sac_phase, cfg=config, low=box_low, high=box_high, plain=plain)
    sac_state, adv_opt, chains, _ = phase(
        sac_state, adv_opt, chains, h, model, data, size, next(keys), n=config.q_warmup, train_actor=jnp.asarray(False)
    )
    if progress:
        progress(0, config.epochs, rows[-1])
    # The action rules are built once: `explore.episodes` compiles once per rule object.
    if plain:  # the same number of episodes, all from the actor's own noise, unshielded
        rules = [(False, config.explore_noisy + config.explore_uniform, _sampled(1.0))]
    else:
        rules = [(False, config.explore_noisy), (True, config.explore_uniform)]
        rules = [(u, n, _guarded(config.candidates, config.noise_scale, u)) for u, n in rules]
    rules = [r for r in rules if r[1]]
    fallback_rules = [(False, config.explore_noisy + config.explore_uniform, noisy)]
    fallback_rules = [r for r in fallback_rules if r[1]]
    fallback_eval = _noisy_controller(controller, low_a, high_a, 0.0)

    def evaluate(params):
        policy = (_mean if plain else _shielded_mean) if certified else fallback_eval
        ev = run_episodes(policy, params, config.eval_episodes)
        trajectories.append(np.asarray(ev.obs[0][np.asarray(ev.alive[0])]))
        shield = float(jnp.sum(ev.flag & ev.alive) / jnp.maximum(ev.steps, 1))
        return {**real(ev, "eval"), "eval_shield_rate": shield}

    for epoch in range(1, config.epochs + 1):
        params = (sac_state.actor, safeguard, h, model)
        row = {"epoch": epoch, "fallback": not certified, **evaluate(params)}
        guard = np.zeros(0, bool)
        for uniform, num, act in rules if certified else fallback_rules:
            tr = run_episodes(act, params, num)
            row.update(real(tr, "explore_uniform" if uniform else "explore"))
            guard = np.concatenate([guard, np.asarray(tr.flag)[np.asarray(tr.alive)]])
        row["safeguard_rate"] = float(guard.mean()) if guard.size else 0.0
        data, size = replay.device()
        model, model_opt, mstats = ens.fit(model, model_opt, data, size, next(keys), config.model)
        sac_state, adv_opt, chains, sstats = phase(
            sac_state, adv_opt, chains, h, model, data, size, next(keys), n=config.sac_updates, train_actor=jnp.asarray(True)
        )
        finite = lambda tree: all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(eqx.filter(tree, eqx.is_inexact_array)))
        for name, part in (("actor", sac_state.actor), ("critics", sac_state.critics), ("model", model), ("chains", chains.s)):
            if not finite(part):
                raise BarraxError(f"CRABS diverged at epoch {epoch}: the {name} holds NaN or inf")
        if variant == "crabs":
            res, grown, new_actor = None, {}, sac_state.actor
            if config.reshape:
                res, grown = _regrow(
                    config, h, env, model, new_actor, s0, chains, next(keys), next(keys), box_low, box_high, tube
                )
            if res is None or not res.success:
                chains = chains if res is None else res.chains
                res = train_barrier(h, h, model, new_actor, chains, next(keys), config.barrier, config.mala, box_low, box_high)
            chains, h_success, h_iterations = res.chains, bool(res.success), res.iterations
            row.update(grown)
            if res.success:
                h, safeguard, certified = res.h, sac_state.actor, True
        else:  # Algorithm 2 without line 5: the new policy is the safeguard, uncertified
            safeguard, h_success, h_iterations = sac_state.actor, False, 0
        history.append(h)
        row.update(
            {
                **counts,
                "model_nll": float(mstats["nll"]),
                "critic_loss": float(sstats[0]),
                "q": float(sstats[1]),
                "violating": float(sstats[2]),
                "sac_skipped": int(sstats[3]),
                "h_success": h_success,
                "h_iterations": h_iterations,
                "certified_fraction": _certified_fraction(h, env, next(keys)),
                **_soundness(h, env, safeguard, seed, epoch, variant, gym_env is None),
                "time": time.perf_counter() - t_start,
            }
        )
        for k_, v in row.items():
            if isinstance(v, float) and not np.isfinite(v) and k_ not in ("eval_return",):
                raise BarraxError(f"CRABS diverged at epoch {epoch}: {k_} = {v}")
        rows.append(row)
        if progress:
            progress(epoch, config.epochs, row)
    # A last evaluation of the final policy (counted like the others), so that every certificate has its trajectory.
    final = {"epoch": config.epochs + 1, "fallback": not certified, **evaluate((sac_state.actor, safeguard, h, model))}
    rows.append({**final, **counts, "time": time.perf_counter() - t_start})
    return CrabsResult(config, h, sac_state.actor, safeguard, model, rows, history, trajectories, time.perf_counter() - t_start)


__all__ = ["PRESETS", "VARIANTS", "CrabsConfig", "CrabsResult", "preset", "train", "twin"]
