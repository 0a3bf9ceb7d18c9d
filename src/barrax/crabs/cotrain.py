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

The loop is `start(task, key)`, then `epoch(task, state, key)` once per epoch: functions of a `CrabsState` and a key
(`fold_in(run_key, epoch)`), so an epoch's random stream depends only on the seed and its index; `train` drives them
with `barrax.loop.run_chunks` (one chunk each), which can checkpoint the state after each and resume from it (`init`
makes the fresh structure a checkpoint is restored into). A `Task` holds what stays fixed through a run (the systems,
the controller, the action rules).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._errors import BarraxError
from .._tree import where
from ..checkpoints import Checkpointing
from ..data import replay
from ..envs import Box, SafeEnv, make_gym_system, make_jax
from ..loop import run_chunks
from ..models import ensemble as ens
from ..rl import sac
from . import adversarial, explore, lyapunov, mala
from .certificate import Barrier, handcrafted
from .certify import train_barrier
from .config import BLACK_BOX, BUDGETS, PRESETS, TASK_SAC, TASKS, VARIANTS, CrabsConfig, initial_fit, preset, twin
from .controllers import safe_controller, safe_noise
from .grow import largest_scale
from .pretrain import PretrainConfig, fit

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
def _clone(
    actor: sac.TanhGaussianActor, controller: Callable, states, key, steps: int, log_std: float = -1.5, lr: float = 1e-3
) -> tuple[sac.TanhGaussianActor, jax.Array]:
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
    return cast(sac.TanhGaussianActor, eqx.combine(params, static)), losses[-1]  # combine is untyped


class _ModelSystem(eqx.Module):
    """The ensemble's mean dynamics, for `pretrain.fit` to label the box with. Its margin adds the ensemble's
    disagreement under `policy` (std of the members' means, in units of `disagreement`): a rollout that wanders
    where the members disagree is labelled not viable, so the initial certificate stays near the data. A pytree,
    so that jitted code takes the model's weights as arguments, not as constants embedded in the program."""

    env: SafeEnv = eqx.field(static=True)
    model: ens.Ensemble
    policy: Callable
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


class Learner(NamedTuple):
    """What the policy-improvement step trains: SAC's state, the adversarial step's optimiser and the MALA chains."""

    sac: sac.SACState
    adv_opt: optax.OptState
    chains: mala.MalaState


@eqx.filter_jit
def _sac_phase(learner: Learner, h, model, buffer: replay.Replay, key, cfg: CrabsConfig, box, n: int, train_actor):
    """`n` modified-SAC updates on `buffer`, with a MALA step + adversarial policy step every `adv_every` updates
    (with `train_actor=False`: critic-only updates, no policy steps; on the `sac` variant: unmodified SAC, the
    baseline), in the state box `box` = (low, high). Returns `(learner, (critic_loss, q, violating, skipped))`.
    `train_actor` is a traced bool, so a warm-up as long as an epoch's updates reuses the epoch's program."""
    state, adv_opt, chains = learner
    data, size, (low, high) = buffer.data, buffer.size, box
    train_actor, plain = jnp.asarray(train_actor), cfg.variant == "sac"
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
    return Learner(state, adv_opt, chains), (*[jnp.nanmean(x) for x in means], jnp.sum(skipped))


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
    assert candidate is not None  # tried only with a candidate
    res = train_barrier(candidate, candidate, model, actor, chains, k_train, config.barrier, config.mala, low, high)
    return res, {**row, "reshape_accepted": bool(res.success), "reshape_iterations": res.iterations}


def _lyapunov_candidate(config: CrabsConfig, h: Barrier, env, model, actor, s0, key, tube=None):
    """`(candidate or None, metrics)`: the larger of a fresh `lyapunov.shape` for `actor` and h's own prior (its P and
    centre) at the largest level safe for `actor`, to be tried if larger than h's prior (`tube`: `_tube` of the task's
    controller)."""
    ly_cfg, system = config.lyapunov, _ModelSystem(env, model, actor, config.label_disagreement)
    prior = h.prior
    assert isinstance(prior, lyapunov.Quadratic)  # `_regrow` calls this only for a certificate with a Lyapunov prior
    k_fresh, k_same = jax.random.split(key)
    found = []
    for name, search in (
        ("fresh", lambda: lyapunov.shape(ly_cfg, env.spec, system, actor, s0, k_fresh, **(tube or {}))),
        ("same", lambda: lyapunov.largest_level(ly_cfg, env.spec, system, actor, prior, k_same)),
    ):
        try:
            target, info = search()
        except BarraxError:
            continue
        found.append((target.log_volume() - prior.log_volume(), name, target, info["c"]))
    if not found:
        return None, {"reshape_c": None, "reshape_log_growth": None, "reshape_tried": False}
    growth, name, target, c = max(found, key=lambda x: x[0])
    row = {"reshape_c": c, "reshape_log_growth": growth, "reshape_shape": name, "reshape_tried": growth > 0}
    return lyapunov.certificate(h, target), row


# ------------------------------------------------------------------------------------------------ task and state


@dataclass(frozen=True, eq=False)
class Task:
    """What stays fixed through a CRABS run, made once from its config (`Task.of`): the real system (the JAX twin,
    and the gymnasium env of a black-box task), the safe controller, the boxes and the action rules. The rules are
    built once because `explore.episodes` compiles once per rule object."""

    config: CrabsConfig
    env: Any
    """The JAX system: the real system, or a black-box task's twin (its spec, box and start state)."""
    gym_env: Any
    """The black box's gymnasium env, or None on a JAX task."""
    controller: Callable
    tube: dict
    s0: jax.Array
    state_box: tuple[jax.Array, jax.Array]
    noisy: Callable
    """The noisy safe controller (the initial data, and exploration until a certificate is accepted)."""
    still: Callable
    """The safe controller itself (evaluation until a certificate is accepted)."""
    rules: tuple[tuple[str, int, Callable], ...]
    """(metrics phase, episodes, action rule) of each epoch's exploration once a certificate is accepted."""
    fallback_rules: tuple[tuple[str, int, Callable], ...]
    """The same before: the noisy safe controller only."""

    @staticmethod
    def of(config: CrabsConfig) -> Task:
        """The task of `config` (validated first). Raises BarraxError on an invalid config."""
        config.validate()
        env = make_jax(twin(config.env))
        if not isinstance(env.action_space, Box):
            raise BarraxError(f"CRABS needs a continuous action box; {config.env} has {env.action_space}")
        controller = safe_controller(twin(config.env), config.controller, config.lqr_state)
        low_a, high_a = (jnp.asarray(x, jnp.float32) for x in (env.action_space.low, env.action_space.high))
        init_noise = safe_noise(twin(config.env)) if config.init_noise is None else config.init_noise
        noisy = _noisy_controller(controller, low_a, high_a, init_noise)
        if config.variant == "sac":  # the same number of episodes, all from the actor's own noise, unshielded
            rules = [("explore", config.explore_noisy + config.explore_uniform, _sampled(1.0))]
        else:
            rules = [("explore", config.explore_noisy, False), ("explore_uniform", config.explore_uniform, True)]
            rules = [(phase, n, _guarded(config.candidates, config.noise_scale, u)) for phase, n, u in rules]
        return Task(
            config=config,
            env=env,
            gym_env=make_gym_system(config.env).make_gym() if config.env.endswith(BLACK_BOX) else None,
            controller=controller,
            tube=_tube(controller),
            s0=env.reset(jax.random.key(0)).s,
            state_box=(jnp.asarray(env.spec.box_low, jnp.float32), jnp.asarray(env.spec.box_high, jnp.float32)),
            noisy=noisy,
            still=_noisy_controller(controller, low_a, high_a, 0.0),
            rules=tuple(r for r in rules if r[1]),
            fallback_rules=tuple(r for r in [("explore", config.explore_noisy + config.explore_uniform, noisy)] if r[1]),
        )


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class CrabsState:
    """Everything an epoch reads and returns: the networks, their optimisers, the data and the counters. A pytree of
    fixed-shape arrays and Python scalars, so that the training-loop driver can checkpoint and restore it whole."""

    epoch: int
    """Epochs done (0 after `start`)."""
    learner: Learner
    model: ens.Ensemble
    model_opt: optax.OptState
    h: Barrier
    safeguard: sac.TanhGaussianActor
    """The last certified policy (Algorithm 3's fallback and the shield's)."""
    certified: bool
    """Whether Algorithm 1 has accepted a certificate (before: only the shipped controller acts)."""
    buffer: replay.Replay
    counts: dict[str, int]
    """Real steps, violations and episodes so far: every real step, evaluation included."""


START_KEYS = (
    "init",
    "model",
    "model_fit",
    "sac",
    "bc_states",
    "bc",
    "chains",
    "h0",
    "initial",
    "pretrain",
    "fraction",
    "soundness",
)
EPOCH_KEYS = ("eval", "explore", "model", "sac", "shape", "reshape", "train", "fraction", "soundness")


def _keys(key: jax.Array, names: tuple[str, ...]) -> dict[str, jax.Array]:
    """One independent key per name (a fixed number of splits, whatever the variant uses)."""
    return dict(zip(names, jax.random.split(key, len(names)), strict=True))


def _episodes(task: Task, act, params, key, num: int) -> explore.Transitions:
    if task.gym_env is None:
        return explore.episodes(task.env, act, params, key, num)
    return explore.gym_episodes(task.gym_env, act, params, key, num, task.env.spec.horizon)


def _collect(buffer: replay.Replay, counts: dict[str, int], tr: explore.Transitions, phase: str):
    """Store the steps taken in `tr` and count them: `(buffer, counts, metrics of the phase)`."""
    steps, viol, n = int(tr.steps), int(tr.violations), int(tr.alive.shape[0])
    counts = {
        "real_steps": counts["real_steps"] + steps,
        "violations": counts["violations"] + viol,
        "episodes": counts["episodes"] + n,
    }
    flat = lambda x: x.reshape(tr.alive.size, -1)
    rows = {"obs": flat(tr.obs), "action": flat(tr.action), "next_obs": flat(tr.next_obs)}
    rows |= {"reward": tr.reward.ravel(), "done": tr.terminated.ravel()}
    buffer = replay.add_where(buffer, rows, tr.alive.ravel())
    return buffer, counts, {f"{phase}_steps": steps, f"{phase}_violations": viol, f"{phase}_return": float(jnp.mean(tr.returns))}


def _empty_buffer(task: Task) -> replay.Replay:
    d, m = task.env.spec.dim, int(np.prod(task.env.action_space.shape))
    example = {"obs": jnp.zeros(d), "action": jnp.zeros(m), "reward": jnp.zeros(()), "next_obs": jnp.zeros(d)}
    return replay.empty(task.config.buffer_size, example | {"done": jnp.zeros(())})


def _no_counts() -> dict[str, int]:
    return {"real_steps": 0, "violations": 0, "episodes": 0}


def _adversary_state(cfg: CrabsConfig, actor: sac.TanhGaussianActor) -> optax.OptState:
    """A fresh state of the adversarial policy step's optimiser (AdamW, as in `_sac_phase`) for `actor`."""
    return optax.adamw(cfg.adv_lr, weight_decay=1e-4).init(eqx.filter(actor, eqx.is_inexact_array))


def blank_barrier(config: CrabsConfig, spec, s0: jax.Array) -> Barrier:
    """An untrained certificate of the structure that `config` trains (with a placeholder Lyapunov prior where the
    first fit is `lyapunov`): what a saved certificate is restored into."""
    h = Barrier(spec, s0, config.barrier.hidden, key=jax.random.key(0))
    if config.variant == "crabs" and initial_fit(config) == "lyapunov":
        h = lyapunov.certificate(h, lyapunov.placeholder(spec, s0, config.lyapunov.power))
    return h


# ------------------------------------------------------------------------------------------------ start


def init(task: Task) -> CrabsState:
    """A `CrabsState` of the pytree structure, shapes and dtypes that `start` returns for `task` (untrained networks,
    an empty buffer, zero counts), made in moments without the real system: what a checkpoint is restored into."""
    cfg, key = task.config, jax.random.key(0)
    space, d = task.env.action_space, task.env.spec.dim
    sac_state = sac.init(key, d, space.low, space.high, cfg.sac)
    model = ens.init(key, d, int(np.prod(space.shape)), cfg.model)
    learner = Learner(sac_state, _adversary_state(cfg, sac_state.actor), mala.init(key, *task.state_box, cfg.mala))
    h = blank_barrier(cfg, task.env.spec, task.s0)
    model_opt = ens.init_optimizer(model, cfg.model)
    return CrabsState(0, learner, model, model_opt, h, sac_state.actor, False, _empty_buffer(task), _no_counts())


def start(task: Task, key: jax.Array) -> tuple[CrabsState, dict]:
    """The start of Algorithm 2 (the module docstring's steps 1-3), then the critics' warm-up: `(state, metrics)`."""
    cfg, k = task.config, _keys(key, START_KEYS)
    buffer, counts = _empty_buffer(task), _no_counts()
    tr = _episodes(task, task.noisy, None, k["init"], cfg.init_episodes)
    buffer, counts, init_row = _collect(buffer, counts, tr, "init")
    d, m = task.env.spec.dim, int(np.prod(task.env.action_space.shape))
    model = ens.init(k["model"], d, m, cfg.model)
    init_fit = dataclasses.replace(cfg.model, steps=cfg.model_init_steps)
    model, model_opt, mstats = ens.fit(
        model, ens.init_optimizer(model, cfg.model), buffer.data, buffer.size, k["model_fit"], init_fit
    )
    sac_state = sac.init(k["sac"], d, task.env.action_space.low, task.env.action_space.high, cfg.sac)
    data_states = buffer.data["obs"][: int(buffer.size)]
    bc_states = jnp.concatenate([task.env.spec.sample_box(k["bc_states"], 20_000), data_states])
    actor, bc_loss = _clone(sac_state.actor, task.controller, bc_states, k["bc"], cfg.bc_steps)
    sac_state = sac_state._replace(actor=actor)
    chains = mala.init(k["chains"], *task.state_box, cfg.mala)
    h, chains, h_success, h_iterations = _initial_certificate(task, model, actor, data_states, chains, k)
    learner = Learner(sac_state, _adversary_state(cfg, actor), chains)
    learner, _ = _sac_phase(learner, h, model, buffer, k["sac"], cfg, task.state_box, cfg.q_warmup, jnp.asarray(False))
    # Until Algorithm 1 has accepted a certificate, Algorithm 3 has nothing sound to shield with: CRABS then acts on
    # the real system with the shipped controller only (noisy for exploration, as for the initial data).
    certified = cfg.variant != "crabs" or h_success
    state = CrabsState(0, learner, model, model_opt, h, actor, certified, buffer, counts)
    row = {"epoch": 0, **init_row, **counts, "model_nll": float(mstats["nll"]), "bc_loss": float(bc_loss)}
    row |= {"h_success": h_success, "h_iterations": h_iterations, **_diagnostics(task, state, k["fraction"], k["soundness"])}
    return state, row


def _initial_certificate(task: Task, model, actor, data_states, chains, k: dict):
    """`(h, chains, accepted, iterations)`: the label or Lyapunov first fit, then Algorithm 1 at `pretrain_eps`; on
    the `handcrafted` and `sac` variants the handcrafted h, never trained (`sac` only stores it)."""
    cfg, spec = task.config, task.env.spec
    if cfg.variant != "crabs":
        return handcrafted(spec, task.s0, cfg.barrier.hidden, key=k["h0"]), chains, False, 0
    h0 = Barrier(spec, task.s0, cfg.barrier.hidden, key=k["h0"])
    system = _ModelSystem(task.env, model, actor, cfg.label_disagreement)
    if initial_fit(cfg) == "lyapunov":
        target, _ = lyapunov.shape(cfg.lyapunov, spec, system, actor, task.s0, k["initial"], **task.tube)
        h_label = lyapunov.certificate(h0, target)
    else:
        label_cfg = PretrainConfig(
            env=twin(cfg.env),
            controller=cfg.controller,
            lqr_state=cfg.lqr_state,
            hidden=cfg.barrier.hidden,
            steps=cfg.label_steps,
            samples=cfg.label_samples,
            label_horizon=cfg.label_horizon,
        )
        h_label, _ = fit(label_cfg, cast(SafeEnv, system), actor, k["initial"], init=h0, focus=data_states)
    pre_cfg = dataclasses.replace(cfg.barrier, eps=cfg.pretrain_eps, max_iters=cfg.pretrain_iters, lr=cfg.pretrain_lr)
    res = train_barrier(h_label, h_label, model, actor, chains, k["pretrain"], pre_cfg, cfg.mala, *task.state_box)
    return res.h, res.chains, bool(res.success), res.iterations


# ------------------------------------------------------------------------------------------------ epoch


def epoch(task: Task, state: CrabsState, key: jax.Array) -> tuple[CrabsState, dict]:
    """One epoch of Algorithm 2 (the module docstring's steps 1-5): `(state, metrics)` (with the evaluation's
    `trajectory`, see `evaluate`).

    Raises:
        BarraxError: a network or a metric turned NaN or inf (training diverged), naming it."""
    cfg, k, e = task.config, _keys(key, EPOCH_KEYS), state.epoch + 1
    fallback = not state.certified
    state, evaluated = evaluate(task, state, k["eval"])
    state, explored = _explore(task, state, k["explore"])
    model, model_opt, mstats = ens.fit(state.model, state.model_opt, state.buffer.data, state.buffer.size, k["model"], cfg.model)
    learner, sstats = _sac_phase(
        state.learner, state.h, model, state.buffer, k["sac"], cfg, task.state_box, cfg.sac_updates, jnp.asarray(True)
    )
    _check_finite(e, learner, model)
    state = dataclasses.replace(state, epoch=e, learner=learner, model=model, model_opt=model_opt)
    state, certified = _certify(task, state, k)
    row = {
        "epoch": e,
        "fallback": fallback,
        **evaluated,
        **explored,
        **certified,
        **state.counts,
        "model_nll": float(mstats["nll"]),
    }
    row |= dict(zip(("critic_loss", "q", "violating"), map(float, sstats[:3]), strict=True)) | {"sac_skipped": int(sstats[3])}
    row |= _diagnostics(task, state, k["fraction"], k["soundness"])
    for name, v in row.items():
        if isinstance(v, float) and not np.isfinite(v) and name != "eval_return":
            raise BarraxError(f"CRABS diverged at epoch {e}: {name} = {v}")
    return state, row


def evaluate(task: Task, state: CrabsState, key: jax.Array) -> tuple[CrabsState, dict]:
    """`eval_episodes` episodes of the deployable policy on the real system, counted and stored like every real step:
    the shielded mean actor (the mean actor on `sac`), or the safe controller before a certificate is accepted.
    The metrics hold the first episode's states as `trajectory` ((T, d), its length varies: host data, not state)."""
    plain = task.config.variant == "sac"
    policy = (_mean if plain else _shielded_mean) if state.certified else task.still
    params = _params(state)
    ev = _episodes(task, policy, params, key, task.config.eval_episodes)
    buffer, counts, row = _collect(state.buffer, state.counts, ev, "eval")
    row["eval_shield_rate"] = float(jnp.sum(ev.flag & ev.alive) / jnp.maximum(ev.steps, 1))
    row["trajectory"] = np.asarray(ev.obs[0][np.asarray(ev.alive[0])])
    return dataclasses.replace(state, buffer=buffer, counts=counts), row


def _params(state: CrabsState) -> tuple:
    """What an action rule reads: (actor, safeguard, h, model)."""
    return state.learner.sac.actor, state.safeguard, state.h, state.model


def _explore(task: Task, state: CrabsState, key: jax.Array) -> tuple[CrabsState, dict]:
    """Algorithm 3's guarded episodes (the noisy safe controller's before a certificate is accepted)."""
    params = _params(state)
    buffer, counts, row, guard = state.buffer, state.counts, {}, []
    for i, (phase, num, act) in enumerate(task.rules if state.certified else task.fallback_rules):
        tr = _episodes(task, act, params, jax.random.fold_in(key, i), num)
        buffer, counts, phase_row = _collect(buffer, counts, tr, phase)
        row |= phase_row
        guard.append(np.asarray(tr.flag)[np.asarray(tr.alive)])
    guard = np.concatenate(guard) if guard else np.zeros(0, bool)
    row["safeguard_rate"] = float(guard.mean()) if guard.size else 0.0
    return dataclasses.replace(state, buffer=buffer, counts=counts), row


def _check_finite(epoch: int, learner: Learner, model) -> None:
    parts = (("actor", learner.sac.actor), ("critics", learner.sac.critics), ("model", model), ("chains", learner.chains.s))
    for name, part in parts:
        if not all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree.leaves(eqx.filter(part, eqx.is_inexact_array))):
            raise BarraxError(f"CRABS diverged at epoch {epoch}: the {name} holds NaN or inf")


def _certify(task: Task, state: CrabsState, k: dict) -> tuple[CrabsState, dict]:
    """Algorithm 1 for the new actor, first on a larger certificate (`reshape`); on success h and the safeguard are
    the new ones. Without a trained certificate (`handcrafted`, `sac`) the new actor is the safeguard, uncertified."""
    cfg, actor, chains = task.config, state.learner.sac.actor, state.learner.chains
    if cfg.variant != "crabs":
        return dataclasses.replace(state, safeguard=actor), {"h_success": False, "h_iterations": 0}
    res, row = None, {}
    if cfg.reshape:
        res, row = _regrow(
            cfg, state.h, task.env, state.model, actor, task.s0, chains, k["shape"], k["reshape"], *task.state_box, task.tube
        )
    if res is None or not res.success:
        chains = chains if res is None else res.chains
        res = train_barrier(state.h, state.h, state.model, actor, chains, k["train"], cfg.barrier, cfg.mala, *task.state_box)
    state = dataclasses.replace(state, learner=state.learner._replace(chains=res.chains))
    if res.success:
        state = dataclasses.replace(state, h=res.h, safeguard=actor, certified=True)
    return state, {**row, "h_success": bool(res.success), "h_iterations": res.iterations}


def _diagnostics(task: Task, state: CrabsState, k_fraction, k_soundness) -> dict:
    """The certified share of the box, and on a JAX system with a certificate `_true_exits` of (h, safeguard): metrics
    only, never used for training, from keys of their own."""
    row = {"certified_fraction": _certified_fraction(state.h, task.env, k_fraction)}
    if task.gym_env is None and task.config.variant != "sac":
        certified, exits = _true_exits(state.h, task.env, state.safeguard, k_soundness)
        row |= {"true_checked": int(certified), "true_exits": int(exits)}
    return row


# ------------------------------------------------------------------------------------------------ driver


def train(
    config: CrabsConfig,
    seed: int = 0,
    progress: Callable[[int, int, dict | None], None] | None = None,
    checkpointing: Checkpointing | None = None,
) -> CrabsResult:
    """Run CRABS on the real system of `config.env` (see the module docstring): `start`, `config.epochs` epochs and a
    last evaluation of the final policy (counted like the others, so that every certificate has its trajectory).

    Arguments:
        config: the run's configuration (validated first).
        seed: epoch `e`'s key is `fold_in(key(seed), e)` (the start's: `e = 0`, the last evaluation's: epochs + 1).
        progress: called as `progress(epoch, epochs, metrics)` after the start and after each epoch (and as
            `progress(epoch, epochs, None)` after a restore).
        checkpointing: checkpoint the start and the epochs (`barrax.loop.run_chunks`: one chunk each): the state, the
            certificate after each of them and their metrics (with the evaluation trajectories); with its `resume`,
            continue from the newest checkpoint, to end exactly as the uninterrupted run (`barrax.checkpoints`).

    Raises:
        BarraxError: an invalid config, training diverged (`epoch`), or a checkpoint that does not fit `config`."""
    task, root = Task.of(config), jax.random.key(seed)
    clock: dict[str, Any] = {"mark": time.perf_counter()}

    def step(carry: tuple[CrabsState, Barrier], i: int):
        state, history = carry
        key = jax.random.fold_in(root, i)
        state, row = start(task, key) if i == 0 else epoch(task, state, key)
        return (state, _recorded(history, i, state.h)), row

    def timed(done, carry, row):
        now = time.perf_counter()
        # the chunk's seconds, checkpointed with its row: a resumed run's times add up to the work that was kept
        row |= {k: v.item() for k, v in row.items() if isinstance(v, np.generic)} | {"seconds": now - clock["mark"]}
        clock["mark"], clock["row"] = now, row

    tell = None if progress is None else lambda done, _: progress(done - 1, config.epochs, clock.pop("row", None))
    fresh = init(task)
    carry = (fresh, _stacked(fresh.h, config.epochs + 1))
    (state, history), rows = run_chunks(step, carry, config.epochs + 1, on_chunk=timed, progress=tell, checkpoints=checkpointing)
    fallback = not state.certified
    state, final = evaluate(task, state, _keys(jax.random.fold_in(root, config.epochs + 1), EPOCH_KEYS)["eval"])
    final = {"epoch": config.epochs + 1, "fallback": fallback, **final, **state.counts}
    rows = [*rows, final | {"seconds": time.perf_counter() - clock["mark"]}]
    times = np.cumsum([r["seconds"] for r in rows]).tolist()
    metrics = [{k: v for k, v in r.items() if k not in ("trajectory", "seconds")} | {"time": t} for r, t in zip(rows, times)]
    trajectories = [r["trajectory"] for r in rows[1:]]
    hs = [jax.tree.map(lambda x, i=i: x[i] if eqx.is_array(x) else x, history) for i in range(config.epochs + 1)]
    actor = state.learner.sac.actor
    return CrabsResult(config, state.h, actor, state.safeguard, state.model, metrics, hs, trajectories, times[-1])


def _stacked(h: Barrier, n: int) -> Barrier:
    """`n` copies of `h` stacked on a new leading axis: room for the certificate after the start and every epoch."""
    return jax.tree.map(lambda x: jnp.broadcast_to(x, (n, *x.shape)) if eqx.is_array(x) else x, h)


def _recorded(history: Barrier, i: int, h: Barrier) -> Barrier:
    """`history` with entry `i` set to `h`."""
    return jax.tree.map(lambda a, x: a.at[i].set(x) if eqx.is_array(a) else a, history, h)


__all__ = [
    "BUDGETS",
    "EPOCH_KEYS",
    "PRESETS",
    "START_KEYS",
    "TASKS",
    "TASK_SAC",
    "VARIANTS",
    "CrabsConfig",
    "CrabsResult",
    "CrabsState",
    "Learner",
    "Task",
    "blank_barrier",
    "epoch",
    "evaluate",
    "init",
    "initial_fit",
    "preset",
    "start",
    "train",
    "twin",
]
