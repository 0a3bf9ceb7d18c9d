"""What the offline learners (CQL, TD3+BC) share: data checks, the observation normaliser, the bounded twin critic,
orthogonal initialisation, Polyak averaging and the jitted, chunked `lax.scan` training loop with vmapped seeds.

The whole dataset lives on the device as a dict of arrays with `sac.BATCH_KEYS` (obs (N, obs_dim), action
(N, act_dim) in env units, reward (N,), next_obs (N, obs_dim), done (N,) bool = terminated); every update draws
its batch inside the scan with uniform indices (`replay.sample` on the whole dataset).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from .._errors import BarraxError
from ..data import replay
from ..loop import run_chunks
from ..nn import MLP, bounded
from .sac import BATCH_KEYS

Data = dict[str, jax.Array]


# ---------------------------------------------------------------------------------------------------------------
# Config and data checks


def check_box(action_low, action_high, action_dim: int | None = None) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The action box as two tuples of floats; scalars broadcast to `action_dim`."""
    low = np.asarray(action_low, np.float64)
    high = np.asarray(action_high, np.float64)
    if action_dim is not None:
        low, high = np.broadcast_to(low, (action_dim,)) if low.ndim == 0 else low, high
        high = np.broadcast_to(high, (action_dim,)) if high.ndim == 0 else high
    low, high = np.atleast_1d(low), np.atleast_1d(high)
    if low.ndim != 1 or low.shape != high.shape or low.size == 0 or (action_dim is not None and low.size != action_dim):
        raise BarraxError(
            f"action_low and action_high must be 1-D of the same length{'' if action_dim is None else f' {action_dim}'}; "
            f"got shapes {low.shape} and {high.shape}"
        )
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)):
        raise BarraxError(f"the action box needs finite low < high in every dimension; got low={low}, high={high}")
    return tuple(low.tolist()), tuple(high.tolist())


def check_data(data: Mapping[str, Any], action_low=None, action_high=None) -> tuple[int, int, int]:
    """Raise `BarraxError` unless `data` is a valid offline dataset; returns (N, obs_dim, action_dim).

    It needs `BATCH_KEYS` (other keys but an optional `mc_return` (N,) are ignored) with shapes (N, obs_dim),
    (N, act_dim), (N,), (N, obs_dim), (N,), finite obs/action/reward/next_obs, `done` boolean (or 0/1), and,
    given a box, actions inside it.
    """
    if not isinstance(data, Mapping):
        raise BarraxError(f"offline data must be a dict with keys {', '.join(BATCH_KEYS)}; got {type(data).__name__}")
    missing = [k for k in BATCH_KEYS if k not in data]
    if missing:
        raise BarraxError(f"offline data lacks {', '.join(missing)}; it needs {', '.join(BATCH_KEYS)}, got {sorted(data)}")
    obs_shape, act_shape = jnp.shape(data["obs"]), jnp.shape(data["action"])
    if len(obs_shape) != 2 or obs_shape[0] < 1 or obs_shape[1] < 1:
        raise BarraxError(f"offline data['obs'] must have shape (N, obs_dim) with N, obs_dim >= 1, got {obs_shape}")
    n, obs_dim = obs_shape
    if len(act_shape) != 2 or act_shape[0] != n or act_shape[1] < 1:
        raise BarraxError(f"offline data['action'] must have shape ({n}, action_dim) (N = {n} from obs), got {act_shape}")
    expected = {"reward": (n,), "next_obs": (n, obs_dim), "done": (n,)}
    for k, shape in expected.items():
        if jnp.shape(data[k]) != shape:
            raise BarraxError(f"offline data['{k}'] must have shape {shape} (N = {n} from obs), got {jnp.shape(data[k])}")
    for k in ("obs", "action", "reward", "next_obs"):
        dtype = jnp.asarray(data[k]).dtype
        if not jnp.issubdtype(dtype, jnp.number) or jnp.issubdtype(dtype, jnp.complexfloating):
            raise BarraxError(f"offline data['{k}'] must be real numbers, got dtype {dtype}")
    low, high = (None, None) if action_low is None else check_box(action_low, action_high, act_shape[1])
    stats = jax.device_get(_data_stats({k: jnp.asarray(data[k]) for k in BATCH_KEYS}, low, high))
    for k in ("obs", "action", "reward", "next_obs"):
        if stats[k]:
            raise BarraxError(f"offline data['{k}'] has {stats[k]} non-finite (NaN or inf) entries")
    if not stats["done"]:
        dtype = jnp.asarray(data["done"]).dtype
        raise BarraxError(f"offline data['done'] must be boolean (terminated) or 0/1, got dtype {dtype} with other values")
    if "mc_return" in data:
        mc = np.asarray(data["mc_return"])
        if mc.shape != (n,) or mc.dtype.kind not in "iuf" or not np.all(np.isfinite(mc)):
            raise BarraxError(
                f"offline data['mc_return'] must be ({n},) finite numbers (N = {n} from obs), got shape {mc.shape} "
                f"dtype {mc.dtype}"
            )
    if stats["outside"] > 1e-5:
        raise BarraxError(
            f"offline data['action'] leaves the action box low={low}, high={high} (by up to {stats['outside']:.3g})"
        )
    return int(n), int(obs_dim), int(act_shape[1])


@functools.partial(jax.jit, static_argnums=(1, 2))
def _data_stats(data, low, high):
    """The data checks in one compiled call: non-finite counts, whether done is 0/1, how far actions leave the box."""
    out = {k: jnp.sum(~jnp.isfinite(data[k].astype(jnp.float32))) for k in ("obs", "action", "reward", "next_obs")}
    done = data["done"]
    out["done"] = jnp.asarray(True) if done.dtype == jnp.bool_ else jnp.all((done == 0) | (done == 1))
    out["outside"] = jnp.zeros(())
    if low is not None:
        a = data["action"].astype(jnp.float32)
        out["outside"] = jnp.maximum(jnp.max(jnp.asarray(low) - a), jnp.max(a - jnp.asarray(high)))
    return out


def to_device(data: Mapping[str, Any]) -> Data:
    """The `BATCH_KEYS` (and `mc_return` if present) of a checked dataset on the device: float32, `done` bool."""
    out = {k: jnp.asarray(data[k], jnp.float32) for k in ("obs", "action", "reward", "next_obs")}
    out["done"] = jnp.asarray(data["done"]).astype(bool)
    if "mc_return" in data:
        out["mc_return"] = jnp.asarray(data["mc_return"], jnp.float32)
    return jax.device_put(out)


def lower_bounded(y: jax.Array, batch: Mapping[str, jax.Array], enabled: bool) -> jax.Array:
    """The Bellman target, raised to the batch's `mc_return` (a lower bound on Q*) if `enabled`.

    Q* = T Q* >= G pointwise, so Q* is still the fixed point of max(T Q, G): the bound only speeds up how fast
    the value of recorded safe trajectories reaches the critic (1M updates do not fit here).
    """
    if not enabled:
        return y
    if "mc_return" not in batch:
        raise BarraxError("mc_lower_bound needs data['mc_return'] (data.relabel.discounted_returns with the learner's gamma)")
    return jnp.maximum(y, batch["mc_return"])


def sample(data: Data, key: jax.Array, batch_size: int) -> Data:
    """`batch_size` transitions drawn uniformly, with replacement, from the whole dataset (inside jit)."""
    n = data["obs"].shape[0]
    return replay.sample(replay.Replay(data, jnp.zeros((), jnp.int32), jnp.asarray(n, jnp.int32)), key, batch_size)


# ---------------------------------------------------------------------------------------------------------------
# Networks


class Normalizer(eqx.Module):
    """obs -> (obs - mean) / std, stored with the networks so they take raw observations (no gradient flows here)."""

    mean: jax.Array
    std: jax.Array

    def __call__(self, obs: jax.Array) -> jax.Array:
        return (obs - jax.lax.stop_gradient(self.mean)) / jax.lax.stop_gradient(self.std)

    @property
    def obs_dim(self) -> int:
        return self.mean.shape[-1]


def action_dim_of(data_or_stats) -> int | None:
    """The action size of a dataset (None for normaliser statistics)."""
    if isinstance(data_or_stats, Mapping) and "action" in data_or_stats and jnp.ndim(data_or_stats["action"]) == 2:
        return int(jnp.shape(data_or_stats["action"])[1])
    return None


@jax.jit
def _mean_std(obs, eps):
    return jnp.mean(obs, axis=0), jnp.std(obs, axis=0) + eps


def normalizer(data_or_stats, enabled: bool, eps: float) -> Normalizer:
    """The normaliser of a dataset (mean and std + eps of `obs`, CORL's `compute_mean_std`), or the identity.

    `data_or_stats` is a dataset dict, a `Normalizer`, or a `(mean, std)` pair; with `enabled=False` only the
    observation size is taken from it (mean 0, std 1).
    """
    if isinstance(data_or_stats, Normalizer):
        mean, std = data_or_stats.mean, data_or_stats.std
    elif isinstance(data_or_stats, Mapping):
        if "obs" not in data_or_stats:
            raise BarraxError(f"init needs the dataset (a dict with 'obs') or (mean, std); got keys {sorted(data_or_stats)}")
        obs = jnp.asarray(data_or_stats["obs"], jnp.float32)
        if obs.ndim != 2 or obs.shape[0] < 1:
            raise BarraxError(f"data['obs'] must have shape (N, obs_dim), got {obs.shape}")
        mean, std = _mean_std(obs, eps)
    elif isinstance(data_or_stats, tuple | list) and len(data_or_stats) == 2:
        mean, std = data_or_stats
    else:
        kind = type(data_or_stats).__name__
        raise BarraxError(f"init needs the dataset (a dict with 'obs'), a Normalizer or (mean, std); got {kind}")
    mean, std = jnp.asarray(mean, jnp.float32), jnp.asarray(std, jnp.float32)
    if mean.ndim != 1 or mean.shape != std.shape or mean.size == 0:
        raise BarraxError(f"observation mean and std must be 1-D of the same length; got shapes {mean.shape} and {std.shape}")
    m, sd = np.asarray(mean), np.asarray(std)
    if not (np.all(np.isfinite(m)) and np.all(sd > 0) and np.all(np.isfinite(sd))):
        raise BarraxError(f"observation mean must be finite and std finite and > 0; got mean={mean}, std={std}")
    if not enabled:
        mean, std = jnp.zeros_like(mean), jnp.ones_like(std)
    return Normalizer(mean, std)


def _host_qr(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    # mode="economic" returns (Q, R); scipy has no annotations, so pyright infers every mode's return at once
    q, r = cast(tuple[np.ndarray, np.ndarray], scipy.linalg.qr(np.asarray(z), mode="economic"))
    return q.astype(np.float32), r.astype(np.float32)


def orthogonal_matrix(key: jax.Array, shape: tuple[int, ...], gain: float) -> jax.Array:
    """`jax.nn.initializers.orthogonal(gain)(key, shape)`, bit for bit, with the QR done by scipy on the host.

    Inside a jitted program XLA:CPU (jaxlib 0.10) runs LAPACK's QR on its intra-op thread pool and splits it over
    that same pool; two QRs at once (the layers of a learner, or a QR batched over 3 or more seeds) can leave every
    thread waiting for a free one, and the program never finishes. scipy's LAPACK is the one jaxlib calls.
    """
    n, m = shape
    k = min(n, m)
    z = jax.random.normal(key, (max(n, m), k), jnp.float32)
    out = (jax.ShapeDtypeStruct(z.shape, jnp.float32), jax.ShapeDtypeStruct((k, k), jnp.float32))
    # pure_callback returns arrays shaped as `out`; it has no return annotation (pyright infers its internals' types)
    q, r = cast(tuple[jax.Array, jax.Array], jax.pure_callback(_host_qr, out, z, vmap_method="sequential"))
    x = q * jnp.sign(jnp.diagonal(r))[None, :]
    return jnp.array(gain, jnp.float32) * (x.T if n < m else x)


def orthogonal(mlp: MLP, key: jax.Array, last_gain: float = 1e-2) -> MLP:
    """CORL's `init_module_weights(orthogonal_init=True)`: hidden weights orthogonal with gain sqrt(2), the last
    layer orthogonal with gain `last_gain`, all biases 0."""
    keys = jax.random.split(key, len(mlp.layers))
    layers = []
    for i, (layer, k) in enumerate(zip(mlp.layers, keys, strict=True)):
        gain = last_gain if i == len(mlp.layers) - 1 else math.sqrt(2.0)
        w = orthogonal_matrix(k, layer.weight.shape, gain)
        assert layer.bias is not None  # barrax.nn.MLP's layers have biases
        layers.append(eqx.tree_at(lambda lin: (lin.weight, lin.bias), layer, (w, jnp.zeros_like(layer.bias))))
    return eqx.tree_at(lambda m: m.layers, mlp, tuple(layers))


def mlp(in_size: int, out_size: int, hidden: Sequence[int], activation: str, ortho: bool, *, key: jax.Array) -> MLP:
    """A `barrax.nn.MLP` with equinox's (PyTorch's) default init, or CORL's orthogonal init."""
    k_net, k_ortho = jax.random.split(key)
    net = MLP(in_size, out_size, tuple(hidden), activation, key=k_net)
    return orthogonal(net, k_ortho) if ortho else net


def rescale(squashed: jax.Array, low, high) -> jax.Array:
    """[-1, 1] -> the box low..high."""
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    return low + 0.5 * (squashed + 1.0) * (high - low)


def unscale(action: jax.Array, low, high) -> jax.Array:
    """The box low..high -> [-1, 1] (the inverse of `rescale`)."""
    low, high = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    return 2.0 * (action - low) / (high - low) - 1.0


class BoundedTwinCritic(eqx.Module):
    """Two Q MLPs on [normalised obs, action scaled to [-1, 1]], stored as ONE MLP with stacked parameters.

    `critic(obs, action) -> (2,)` takes a raw observation and an action in env units. With `scale` set (bounded
    critics), Q = scale * sigmoid(raw) in [0, scale] (scale = 1 / (1 - gamma)); else Q = raw. With `fused` the
    two nets run as one batched matmul per layer (vmap over the stacked parameters), else one after the other;
    the values are the same up to float rounding.
    """

    norm: Normalizer
    nets: MLP  # every array has a leading axis of size 2
    low: tuple[float, ...] = eqx.field(static=True)
    high: tuple[float, ...] = eqx.field(static=True)
    scale: float | None = eqx.field(static=True)
    fused: bool = eqx.field(static=True)

    def __init__(self, norm: Normalizer, low, high, hidden, activation: str, ortho: bool, scale, fused, *, key):
        self.norm, self.low, self.high = norm, tuple(map(float, low)), tuple(map(float, high))
        self.scale, self.fused = (None if scale is None else float(scale)), bool(fused)
        size = norm.obs_dim + len(self.low)
        make = lambda k: mlp(size, 1, hidden, activation, ortho, key=k)  # noqa: E731
        self.nets = eqx.filter_vmap(make)(jax.random.split(key, 2))

    def member(self, i: int) -> MLP:
        """The i-th Q MLP (0 or 1) on its own."""
        return jax.tree.map(lambda x: x[i] if eqx.is_array(x) else x, self.nets)

    def raw(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        """The two raw (pre-sigmoid) outputs, shape (2,)."""
        x = jnp.concatenate([self.norm(obs), unscale(action, self.low, self.high)])
        if self.fused:
            return eqx.filter_vmap(lambda net: net(x)[0])(self.nets)
        return jnp.stack([self.member(0)(x)[0], self.member(1)(x)[0]])

    def head(self, raw: jax.Array) -> jax.Array:
        return raw if self.scale is None else bounded(raw, 0.0, self.scale)

    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        return self.head(self.raw(obs, action))

    def min_q(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        return jnp.min(self(obs, action))

    @property
    def obs_dim(self) -> int:
        return self.norm.obs_dim

    @property
    def action_dim(self) -> int:
        return len(self.low)


def critic_scale(bounded_: bool, gamma: float) -> float | None:
    return 1.0 / (1.0 - gamma) if bounded_ else None


def params(module):
    return eqx.filter(module, eqx.is_array)


def polyak(target, online, tau: float | jax.Array):
    """target + tau (online - target) on every array (exact where they are equal, e.g. the normaliser)."""
    return jax.tree.map(lambda t, o: t + tau * (o - t) if eqx.is_array(t) else t, target, online)


def q_value(critic: BoundedTwinCritic, obs: jax.Array, action: jax.Array) -> jax.Array:
    """min of the twin critics at one unbatched (raw obs, action in env units)."""
    return critic.min_q(jnp.asarray(obs, jnp.float32), jnp.asarray(action, jnp.float32))


# ---------------------------------------------------------------------------------------------------------------
# The training loop


def typed_key(key) -> jax.Array:
    key = jnp.asarray(key)
    # jax.dtypes.issubdtype is public; jax re-exports it without `as`, which pyright reads as private
    if not jax.dtypes.issubdtype(key.dtype, jax.dtypes.prng_key):  # pyright: ignore[reportPrivateImportUsage]
        raise BarraxError("train needs a typed key from jax.random.key(seed) (or a 1-D stack of them for seeds)")
    if key.ndim > 1:
        raise BarraxError(f"key must be one key or a 1-D stack of keys (one per seed), got shape {key.shape}")
    return key


class Loop:
    """The jitted chunk function of one learner: `length` updates in a `lax.scan`, optionally vmapped over seeds.

    `run(state, data, key, index)`: update u of the chunk uses key split(fold_in(key, index), length)[u], split
    in a batch key and an update key. Returns the new state and the chunk means of the update metrics (NaN-ignoring, but
    for the critic loss). `traces`
    counts the traces (one per data shape).
    """

    def __init__(self, update: Callable, cfg, seeds: bool, length: int):
        self.update, self.cfg, self.length, self.traces = update, cfg, length, 0

        def chunk(state, data, key, index):
            self.traces += 1

            def one(s, k):
                k_batch, k_update = jax.random.split(k)
                return self.update(s, sample(data, k_batch, cfg.batch_size), k_update, cfg)

            keys = jax.random.split(jax.random.fold_in(key, index), length)
            state, m = jax.lax.scan(one, state, keys)
            # NaN marks a metric an update did not compute (TD3+BC's delayed actor); the critic loss must stay finite
            return state, {k: jnp.mean(v) if k == "critic_loss" else jnp.nanmean(v) for k, v in m.items()}

        self.run = eqx.filter_jit(jax.vmap(chunk, in_axes=(0, None, 0, None)) if seeds else chunk)


@functools.lru_cache(maxsize=16)
def compiled(update: Callable, cfg, seeds: bool, length: int) -> Loop:
    """One `Loop` per (update function, config, seed axis, chunk length); jit caches per data shape.

    `train` passes the config with `num_updates = chunk_updates`, so runs that differ only in their length share it.
    """
    return Loop(update, cfg, seeds, length)


@functools.lru_cache(maxsize=16)
def initializer(fresh: Callable, cfg, low: tuple, high: tuple, seeds: bool) -> Callable:
    """`fresh(key, norm, low, high, cfg)` jitted (one compile instead of many small eager ones), vmapped over keys
    if `seeds`: `fn(key, norm)`."""
    one = lambda k, norm: fresh(k, norm, low, high, cfg)  # noqa: E731
    return eqx.filter_jit(jax.vmap(one, in_axes=(0, None)) if seeds else one)


class Chunks(NamedTuple):
    """A learner's training as `barrax.loop.run_chunks` drives it (what `train` runs), for a caller that drives it
    itself, e.g. with more state carried beside the learner's.

    Attributes:
        state: the learner before the first update.
        step: `step(state, i) -> (state, metrics)` runs chunk `i` (0-based), a function of `(state, i)` only: update
            u of chunk i draws its batch and its noise from `fold_in(key, i)` (`Loop`), so a run resumed at chunk i
            is the uninterrupted one.
        check: `check(i, metrics)` raises BarraxError if chunk i's critic loss is not finite.
        n_chunks: `num_updates / chunk_updates`.
        seeds: whether the state has a leading seed axis.
    """

    state: Any
    step: Callable[[Any, int], tuple[Any, dict]]
    check: Callable[[int, dict], None]
    n_chunks: int
    seeds: bool

    def metrics(self, rows: Sequence[Mapping[str, Any]]) -> dict[str, np.ndarray]:
        """`run_chunks`' per-chunk rows as arrays of shape (chunks,), or (S, chunks) with seeds."""
        axis = 1 if self.seeds else 0
        return {k: np.stack([r[k] for r in rows], axis=axis) for k in rows[0]}


def chunks(
    name: str,
    update: Callable,
    fresh: Callable,
    data: Mapping[str, Any],
    cfg,
    key: jax.Array,
    *,
    init_state=None,
    action_low: float | Sequence[float] = -1.0,
    action_high: float | Sequence[float] = 1.0,
) -> Chunks:
    """`cfg.num_updates` updates of `update` on `data` in chunks of `cfg.chunk_updates`, ready to run.

    `fresh(key, norm, low, high, cfg)` builds a fresh learner (vmapped over the keys for seeds) unless
    `init_state` is given; `norm` is the dataset's `Normalizer` (or the identity). `name` names the learner in
    the divergence error.

    Raises:
        BarraxError: an invalid config, key, dataset or action box, or an `init_state` that does not fit them."""
    cfg.validate()
    key = typed_key(key)
    n, obs_dim, a_dim = check_data(data, action_low, action_high)
    low, high = check_box(action_low, action_high, a_dim)
    seeds = key.ndim == 1
    device_data = to_device(data)
    k_init, k_run = (jax.vmap(jax.random.split, out_axes=1) if seeds else jax.random.split)(key)
    if init_state is None:
        norm = normalizer(data, cfg.normalize_obs, cfg.obs_std_eps)
        state = initializer(fresh, cfg, low, high, seeds)(k_init, norm)
    else:
        state = init_state
        if (state.actor.obs_dim, state.actor.action_dim) != (obs_dim, a_dim):
            raise BarraxError(
                f"init_state is for obs_dim {state.actor.obs_dim} and action_dim {state.actor.action_dim}; "
                f"the data has {obs_dim} and {a_dim}"
            )
        lead = {np.shape(x)[:1] for x in jax.tree.leaves(eqx.filter(state, eqx.is_array))}
        step = state.step
        if (np.ndim(step) == 1) != seeds or (seeds and lead != {key.shape}):
            raise BarraxError(
                f"init_state must have a leading seed axis of size {key.shape[0]} to train with a stack of keys"
                if seeds
                else f"init_state has a leading seed axis (step shape {np.shape(step)}); pass a 1-D stack of keys"
            )
    loop = compiled(update, dataclasses.replace(cfg, num_updates=cfg.chunk_updates), seeds, cfg.chunk_updates)

    def chunk(state, i):
        state, m = loop.run(state, device_data, k_run, jnp.asarray(i, jnp.int32))
        return state, {**m, "step": state.step}

    def check(_, m):
        if not np.all(np.isfinite(m["critic_loss"])):
            raise BarraxError(f"{name} diverged: critic loss {m['critic_loss']} at update {m['step']}")

    return Chunks(state, chunk, check, cfg.num_updates // cfg.chunk_updates, seeds)


def train(
    learner: Chunks,
    *,
    on_chunk: Callable[[int, Any, dict], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
):
    """Run every chunk of `learner` (`chunks`); returns the final state and the per-chunk metrics (`Chunks.metrics`).

    `on_chunk(i, state, metrics)` (i = 1..chunks, metrics of that chunk on the host) and `progress(i, chunks)`
    are called between chunks.
    """
    step, n = learner.step, learner.n_chunks
    state, rows = run_chunks(step, learner.state, n, check=learner.check, on_chunk=on_chunk, progress=progress)
    return state, learner.metrics(rows)


def loop_checks(cfg) -> tuple[dict[str, bool], dict[str, str]]:
    """The config checks both learners share (fields num_updates, chunk_updates, batch_size, gamma, tau)."""
    checks = {
        "num_updates": cfg.num_updates > 0,
        "chunk_updates": 0 < cfg.chunk_updates <= cfg.num_updates and cfg.num_updates % cfg.chunk_updates == 0,
        "batch_size": cfg.batch_size > 0,
        "gamma": 0 <= cfg.gamma < 1,
        "tau": 0 < cfg.tau <= 1,
    }
    allowed = {
        "num_updates": ">= 1",
        "chunk_updates": f"a divisor of num_updates={cfg.num_updates}",
        "gamma": "in [0, 1)",
        "tau": "in (0, 1]",
    }
    return checks, allowed
