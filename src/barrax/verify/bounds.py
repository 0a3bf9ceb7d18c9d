"""Bound propagation through JAX functions: interval (IBP) and linear (CROWN-style) bounds over an input box.

`bounds(fn, lo, hi)` traces `fn` to a jaxpr and interprets it on bound objects instead of arrays. Every value
carries an interval `[lo, hi]` and two affine functions of the input, `al @ x + bl <= value <= au @ x + bu`,
valid for every `x` in the box. Linear primitives map the affine bounds exactly; nonlinear ones use linear
relaxations over the value's interval (tangents and chords of convex and concave functions, chords widened by
`max|f''| w^2 / 8` otherwise, McCormick planes for products), and the interval is the intersection of the
interval rule and the concretised affine bounds. It is jittable and vmappable over boxes.

Float32 rounding is covered by an outward slack of `SLACK` (relative) at every operation, not by directed
rounding; matrix products run at full float32 precision on every device (`lax.Precision.HIGHEST`), whatever
`jax_default_matmul_precision` says. Unsupported primitives raise a `BarraxError` that names them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.extend import core as jcore

from .._errors import BarraxError

SLACK = 1e-6
_TINY = 1e-30


class Bound(NamedTuple):
    """Bounds of one array value of shape S over the input box; `al`, `au` have shape (d,) + S.

    The affine bounds are in the offset from the box centre c: `al @ (x - c) + bl <= value <= au @ (x - c) + bu`
    (centred coordinates keep slopes rounded in float32 from shifting the bounds on small boxes far from 0).
    """

    lo: jax.Array
    hi: jax.Array
    al: jax.Array
    bl: jax.Array
    au: jax.Array
    bu: jax.Array


class BoolBound(NamedTuple):
    """A boolean value over the box: whether it may be True and whether it may be False, per element."""

    may_true: jax.Array
    may_false: jax.Array


class _Ctx(NamedTuple):
    radius: jax.Array  # (d,): half the box width; the affine bounds are in x - centre

    @property
    def d(self) -> int:
        return self.radius.shape[0]


def _spread(ctx: _Ctx, a):
    """max over the box of |a @ (x - c)|, per element."""
    return jnp.sum(jnp.abs(a) * ctx.radius.reshape((-1,) + (1,) * (a.ndim - 1)), axis=0)


def _concretize(ctx: _Ctx, a, b, lower: bool):
    return b - _spread(ctx, a) if lower else b + _spread(ctx, a)


def _make(ctx: _Ctx, lo, hi, al, bl, au, bu) -> Bound:
    """Widen by the rounding slack, intersect the interval with the concretised affine bounds."""
    bl = bl - SLACK * (jnp.abs(bl) + _spread(ctx, al)) - _TINY
    bu = bu + SLACK * (jnp.abs(bu) + _spread(ctx, au)) + _TINY
    lo = lo - SLACK * jnp.abs(lo) - _TINY
    hi = hi + SLACK * jnp.abs(hi) + _TINY
    # An unbounded or NaN affine bound degrades to the interval, so infinities never turn into NaN downstream.
    bad_l = ~jnp.isfinite(bl) | ~jnp.all(jnp.isfinite(al), axis=0)
    bad_u = ~jnp.isfinite(bu) | ~jnp.all(jnp.isfinite(au), axis=0)
    al, bl = jnp.where(bad_l, 0.0, al), jnp.where(bad_l, lo, bl)
    au, bu = jnp.where(bad_u, 0.0, au), jnp.where(bad_u, hi, bu)
    lo = jnp.maximum(lo, _concretize(ctx, al, bl, True))
    hi = jnp.minimum(hi, _concretize(ctx, au, bu, False))
    return Bound(lo, hi, al, bl, au, bu)


def _lift(ctx: _Ctx, x) -> Bound:
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    z = jnp.zeros((ctx.d,) + x.shape, x.dtype)
    return Bound(x, x, z, x, z, x)


def _const_bound(ctx: _Ctx, lo, hi, shape) -> Bound:
    lo, hi = jnp.broadcast_to(lo, shape), jnp.broadcast_to(hi, shape)
    z = jnp.zeros((ctx.d,) + tuple(shape), lo.dtype)
    return Bound(lo, hi, z, lo, z, hi)


def _is_bound(v) -> bool:
    return isinstance(v, (Bound, BoolBound))


def _is_boolish(v) -> bool:
    return isinstance(v, BoolBound) or (not isinstance(v, Bound) and jnp.asarray(v).dtype == bool)


# ---------------------------------------------------------------- linear maps


def _scale(ctx: _Ctx, x: Bound, c) -> Bound:
    """c * x for a constant c (broadcast against x)."""
    p, n = jnp.maximum(c, 0), jnp.minimum(c, 0)
    t = _times
    return _make(
        ctx,
        t(p, x.lo) + t(n, x.hi),
        t(p, x.hi) + t(n, x.lo),
        p * x.al + n * x.au,
        t(p, x.bl) + t(n, x.bu),
        p * x.au + n * x.al,
        t(p, x.bu) + t(n, x.bl),
    )


def _affine_lower(x: Bound, s, i):
    """The affine lower bound of s * x + i for per-element slopes s."""
    p, n = jnp.maximum(s, 0), jnp.minimum(s, 0)
    return p * x.al + n * x.au, _times(p, x.bl) + _times(n, x.bu) + i


def _affine_upper(x: Bound, s, i):
    p, n = jnp.maximum(s, 0), jnp.minimum(s, 0)
    return p * x.au + n * x.al, _times(p, x.bu) + _times(n, x.bl) + i


def _times(c, v):
    """c * v with 0 * inf = 0 (a zero slope ignores an unbounded offset)."""
    return jnp.where(c == 0, 0.0, c * v)


def _add(ctx, x: Bound, y: Bound) -> Bound:
    return _make(ctx, x.lo + y.lo, x.hi + y.hi, x.al + y.al, x.bl + y.bl, x.au + y.au, x.bu + y.bu)


def _neg(ctx, x: Bound) -> Bound:
    return _make(ctx, -x.hi, -x.lo, -x.au, -x.bu, -x.al, -x.bl)


def _sub(ctx, x: Bound, y: Bound) -> Bound:
    return _make(ctx, x.lo - y.hi, x.hi - y.lo, x.al - y.au, x.bl - y.bu, x.au - y.al, x.bu - y.bl)


def _structural(ctx, prim, params, args: list[Bound]) -> Bound:
    """A primitive that only selects, copies or sums elements: apply it to every component."""

    def apply(*xs):
        return prim.bind(*xs, **params)

    lo = apply(*[a.lo for a in args])
    hi = apply(*[a.hi for a in args])
    bl = apply(*[a.bl for a in args])
    bu = apply(*[a.bu for a in args])
    al = jax.vmap(apply)(*[a.al for a in args])
    au = jax.vmap(apply)(*[a.au for a in args])
    return Bound(lo, hi, al, bl, au, bu)


def _dot(ctx, prim, params, lhs, rhs) -> Bound:
    """dot_general with one constant operand (a weight matrix), in full float32 whatever the default precision.

    Why: `SLACK` covers float32 rounding only; a GPU's default float32 matmul may round its inputs to TF32."""
    if _is_bound(lhs) and _is_bound(rhs):
        raise BarraxError("bound propagation: dot_general of two bounded operands is not supported")
    params = {**params, "precision": (lax.Precision.HIGHEST, lax.Precision.HIGHEST)}
    x, w, x_left = (lhs, rhs, True) if _is_bound(lhs) else (rhs, lhs, False)
    wp, wn = jnp.maximum(w, 0), jnp.minimum(w, 0)

    def dg(a, m):
        return prim.bind(a, m, **params) if x_left else prim.bind(m, a, **params)

    vdg = jax.vmap(dg, in_axes=(0, None))
    return _make(
        ctx,
        dg(x.lo, wp) + dg(x.hi, wn),
        dg(x.hi, wp) + dg(x.lo, wn),
        vdg(x.al, wp) + vdg(x.au, wn),
        dg(x.bl, wp) + dg(x.bu, wn),
        vdg(x.au, wp) + vdg(x.al, wn),
        dg(x.bu, wp) + dg(x.bl, wn),
    )


# ---------------------------------------------------------------- nonlinear elementwise functions


def _relax(ctx, x: Bound, lo, hi, sl, il, su, iu) -> Bound:
    """Compose the per-element relaxation `sl*v + il <= f(v) <= su*v + iu` (v in [x.lo, x.hi]) with x's bounds."""
    ok = jnp.isfinite(sl) & jnp.isfinite(il) & jnp.isfinite(su) & jnp.isfinite(iu)
    sl, su = jnp.where(ok, sl, 0.0), jnp.where(ok, su, 0.0)
    il, iu = jnp.where(ok, il, lo), jnp.where(ok, iu, hi)
    al, bl = _affine_lower(x, sl, il)
    au, bu = _affine_upper(x, su, iu)
    return _make(ctx, lo, hi, al, bl, au, bu)


def _narrow(x: Bound):
    w = x.hi - x.lo
    return w <= 1e-7 * (1 + jnp.abs(x.lo) + jnp.abs(x.hi))


def _convex(ctx, x: Bound, f, df, lo, hi) -> Bound:
    """f convex on [x.lo, x.hi]: chord above, tangent at the midpoint below; [lo, hi] is f's range."""
    lw, u = x.lo, x.hi
    narrow = _narrow(x)
    m = (lw + u) / 2
    k = jnp.where(narrow, 0.0, (f(u) - f(lw)) / jnp.where(narrow, 1.0, u - lw))
    su, iu = k, f(lw) - k * lw
    sl, il = df(m), f(m) - df(m) * m
    sl, il = jnp.where(narrow, 0.0, sl), jnp.where(narrow, lo, il)
    su, iu = jnp.where(narrow, 0.0, su), jnp.where(narrow, hi, iu)
    return _relax(ctx, x, lo, hi, sl, il, su, iu)


def _concave(ctx, x: Bound, f, df, lo, hi) -> Bound:
    """f concave on [x.lo, x.hi]: chord below, tangent at the midpoint above."""
    lw, u = x.lo, x.hi
    narrow = _narrow(x)
    m = (lw + u) / 2
    k = jnp.where(narrow, 0.0, (f(u) - f(lw)) / jnp.where(narrow, 1.0, u - lw))
    sl, il = k, f(lw) - k * lw
    su, iu = df(m), f(m) - df(m) * m
    sl, il = jnp.where(narrow, 0.0, sl), jnp.where(narrow, lo, il)
    su, iu = jnp.where(narrow, 0.0, su), jnp.where(narrow, hi, iu)
    return _relax(ctx, x, lo, hi, sl, il, su, iu)


def _curved(ctx, x: Bound, f, curvature, lo, hi) -> Bound:
    """Any twice-differentiable f with |f''| <= curvature on the interval: the chord, widened by c w^2 / 8."""
    lw, u = x.lo, x.hi
    narrow = _narrow(x)
    k = jnp.where(narrow, 0.0, (f(u) - f(lw)) / jnp.where(narrow, 1.0, u - lw))
    gap = curvature * (u - lw) ** 2 / 8
    i = f(lw) - k * lw
    sl, il = jnp.where(narrow, 0.0, k), jnp.where(narrow, lo, i - gap)
    su, iu = jnp.where(narrow, 0.0, k), jnp.where(narrow, hi, i + gap)
    return _relax(ctx, x, lo, hi, sl, il, su, iu)


def _sshape(ctx, x: Bound, f, df, curvature) -> Bound:
    """Increasing f, convex below 0 and concave above (tanh, sigmoid); mixed intervals take the tighter of
    the widened chord and the two mean-value lines of slope min(f'(lw), f'(u)) through the end points."""
    lw, u = x.lo, x.hi
    lo, hi = f(lw), f(u)
    cvx, ccv, mixed = _convex(ctx, x, f, df, lo, hi), _concave(ctx, x, f, df, lo, hi), _curved(ctx, x, f, curvature, lo, hi)
    k = jnp.minimum(df(lw), df(u))
    mv = _relax(ctx, x, lo, hi, k, f(lw) - k * lw, k, f(u) - k * u)
    use_mv = (f(u) - f(lw) - k * (u - lw)) < curvature * (u - lw) ** 2 / 4
    mixed = Bound(*[jnp.where(use_mv, a, b) for a, b in zip(mv, mixed)])
    return Bound(*[jnp.where(lw >= 0, c, jnp.where(u <= 0, v, m)) for c, v, m in zip(ccv, cvx, mixed)])


def _relu(ctx, x: Bound) -> Bound:
    lw, u = x.lo, x.hi
    lo, hi = jnp.maximum(lw, 0), jnp.maximum(u, 0)
    active, dead = lw >= 0, u <= 0
    k = jnp.where(active | dead, 0.0, u / jnp.where(active | dead, 1.0, u - lw))
    su = jnp.where(active, 1.0, jnp.where(dead, 0.0, k))
    iu = jnp.where(active | dead, 0.0, -k * lw)
    sl = jnp.where(active, 1.0, jnp.where(dead, 0.0, (u > -lw).astype(lw.dtype)))
    return _relax(ctx, x, lo, hi, sl, jnp.zeros_like(lw), su, iu)


def _abs(ctx, x: Bound) -> Bound:
    lw, u = x.lo, x.hi
    pos, neg = lw >= 0, u <= 0
    lo = jnp.where(pos, lw, jnp.where(neg, -u, 0.0))
    hi = jnp.maximum(-lw, u)
    k = jnp.where(pos | neg, 0.0, (u + lw) / jnp.where(pos | neg, 1.0, u - lw))
    su = jnp.where(pos, 1.0, jnp.where(neg, -1.0, k))
    iu = jnp.where(pos | neg, 0.0, -lw - k * lw)
    sl = jnp.where(pos, 1.0, jnp.where(neg, -1.0, jnp.where(u > -lw, 1.0, -1.0)))  # |x| >= +-x
    return _relax(ctx, x, lo, hi, sl, jnp.zeros_like(lw), su, iu)


def _max(ctx, x: Bound, y: Bound) -> Bound:
    r = _add(ctx, y, _relu(ctx, _sub(ctx, x, y)))  # max(x, y) = y + relu(x - y) for the linear bounds
    return r._replace(lo=jnp.maximum(r.lo, jnp.maximum(x.lo, y.lo)), hi=jnp.minimum(r.hi, jnp.maximum(x.hi, y.hi)))


def _min(ctx, x: Bound, y: Bound) -> Bound:
    r = _sub(ctx, x, _relu(ctx, _sub(ctx, x, y)))
    return r._replace(lo=jnp.maximum(r.lo, jnp.minimum(x.lo, y.lo)), hi=jnp.minimum(r.hi, jnp.minimum(x.hi, y.hi)))


def _sin_range(lw, u):
    """The exact range of sin on [lw, u]."""
    two_pi = 2 * math.pi
    has_max = jnp.ceil((lw - math.pi / 2) / two_pi) <= jnp.floor((u - math.pi / 2) / two_pi)
    has_min = jnp.ceil((lw + math.pi / 2) / two_pi) <= jnp.floor((u + math.pi / 2) / two_pi)
    a, b = jnp.sin(lw), jnp.sin(u)
    return jnp.where(has_min, -1.0, jnp.minimum(a, b)), jnp.where(has_max, 1.0, jnp.maximum(a, b))


def _sin(ctx, x: Bound) -> Bound:
    lo, hi = _sin_range(x.lo, x.hi)
    return _curved(ctx, x, jnp.sin, 1.0, lo, hi)


def _cos(ctx, x: Bound) -> Bound:
    lo, hi = _sin_range(x.lo + math.pi / 2, x.hi + math.pi / 2)
    return _curved(ctx, x, jnp.cos, 1.0, lo, hi)


def _power(ctx, x: Bound, n: int) -> Bound:
    lw, u = x.lo, x.hi
    f = lambda v: v**n
    df = lambda v: n * v ** (n - 1)
    if n == 1:
        return x
    if n % 2 == 0:
        lo = jnp.where((lw <= 0) & (u >= 0), 0.0, jnp.minimum(f(lw), f(u)))
        return _convex(ctx, x, f, df, lo, jnp.maximum(f(lw), f(u)))
    curv = n * (n - 1) * jnp.maximum(jnp.abs(lw), jnp.abs(u)) ** (n - 2)
    return _curved(ctx, x, f, curv, f(lw), f(u))


def _mul(ctx, x: Bound, y: Bound) -> Bound:
    """McCormick relaxation of x * y; per element the tighter of the two planes on each side."""
    xl, xu, yl, yu = x.lo, x.hi, y.lo, y.hi
    prods = jnp.stack([_times(xl, yl), _times(xl, yu), _times(xu, yl), _times(xu, yu)])
    lo, hi = jnp.min(prods, 0), jnp.max(prods, 0)

    def plane(cx, cy, c, lower):
        fx = _affine_lower(x, cx, 0.0) if lower else _affine_upper(x, cx, 0.0)
        fy = _affine_lower(y, cy, 0.0) if lower else _affine_upper(y, cy, 0.0)
        a, b = fx[0] + fy[0], fx[1] + fy[1] + c
        return a, b, _concretize(ctx, a, b, lower)

    l1, l2 = plane(yl, xl, -xl * yl, True), plane(yu, xu, -xu * yu, True)
    u1, u2 = plane(yu, xl, -xl * yu, False), plane(yl, xu, -xu * yl, False)
    pick_l, pick_u = l1[2] >= l2[2], u1[2] <= u2[2]
    al, bl = jnp.where(pick_l, l1[0], l2[0]), jnp.where(pick_l, l1[1], l2[1])
    au, bu = jnp.where(pick_u, u1[0], u2[0]), jnp.where(pick_u, u1[1], u2[1])
    return _make(ctx, lo, hi, al, bl, au, bu)


def _recip(ctx, y: Bound) -> Bound:
    lw, u = y.lo, y.hi
    pos, neg = lw > 0, u < 0
    f, df = lambda v: 1 / v, lambda v: -1 / v**2
    safe = lambda v: jnp.where(pos | neg, v, 1.0)
    lo = jnp.where(pos | neg, 1 / safe(u), -jnp.inf)
    hi = jnp.where(pos | neg, 1 / safe(lw), jnp.inf)
    ys = Bound(safe(lw), safe(u), y.al, y.bl, y.au, y.bu)
    cvx = _convex(ctx, ys, f, df, lo, hi)
    ccv = _concave(ctx, ys, f, df, lo, hi)
    pick = lambda a, b: jnp.where(pos, a, b)
    out = Bound(*[pick(a, b) for a, b in zip(cvx, ccv)])
    bad = ~(pos | neg)
    z = jnp.zeros_like(out.al)
    return Bound(
        jnp.where(bad, -jnp.inf, out.lo),
        jnp.where(bad, jnp.inf, out.hi),
        jnp.where(bad, z, out.al),
        jnp.where(bad, -jnp.inf, out.bl),
        jnp.where(bad, z, out.au),
        jnp.where(bad, jnp.inf, out.bu),
    )


_LOG_GUARD = 1e-30


def _unary(ctx, name: str, x: Bound, params) -> Bound:
    lw, u = x.lo, x.hi
    if name == "exp":
        return _convex(ctx, x, jnp.exp, jnp.exp, jnp.exp(lw), jnp.exp(u))
    if name == "expm1":
        return _convex(ctx, x, jnp.expm1, jnp.exp, jnp.expm1(lw), jnp.expm1(u))
    if name in ("log", "log1p", "sqrt"):
        floor = {"log": 0.0, "log1p": -1.0, "sqrt": 0.0}[name]
        f = {"log": jnp.log, "log1p": jnp.log1p, "sqrt": jnp.sqrt}[name]
        df = {"log": lambda v: 1 / v, "log1p": lambda v: 1 / (1 + v), "sqrt": lambda v: 0.5 / jnp.sqrt(v)}[name]
        valid = lw > floor if name != "sqrt" else lw >= 0
        lsafe = jnp.where(valid, lw, floor + _LOG_GUARD)
        xs = Bound(lsafe, jnp.maximum(u, lsafe), x.al, x.bl, x.au, x.bu)
        out = _concave(ctx, xs, f, df, f(lsafe), f(jnp.maximum(u, lsafe)))
        if name == "sqrt":
            return out  # sqrt is only undefined below 0; NaN inputs stay unresolved through lo/hi checks
        return out._replace(
            lo=jnp.where(valid, out.lo, -jnp.inf), bl=jnp.where(valid, out.bl, -jnp.inf), al=jnp.where(valid, out.al, 0.0)
        )
    if name == "tanh":
        return _sshape(ctx, x, jnp.tanh, lambda v: 1 - jnp.tanh(v) ** 2, 4 / (3 * math.sqrt(3)))
    if name == "logistic":
        dsig = lambda v: jax.nn.sigmoid(v) * (1 - jax.nn.sigmoid(v))
        return _sshape(ctx, x, jax.nn.sigmoid, dsig, 0.0962250448649376)
    if name == "sin":
        return _sin(ctx, x)
    if name == "cos":
        return _cos(ctx, x)
    if name == "integer_pow":
        n = params["y"]
        if n < 1:
            raise BarraxError(f"bound propagation: integer_pow with exponent {n} is not supported (only n >= 1)")
        return _power(ctx, x, n)
    if name == "square":
        return _power(ctx, x, 2)
    if name == "abs":
        return _abs(ctx, x)
    if name == "neg":
        return _neg(ctx, x)
    if name == "sign":
        lo = jnp.where(lw > 0, 1.0, jnp.where(u < 0, -1.0, jnp.where(lw == 0, 0.0, -1.0)))
        hi = jnp.where(u < 0, -1.0, jnp.where(lw > 0, 1.0, jnp.where(u == 0, 0.0, 1.0)))
        return _const_bound(ctx, lo, hi, lw.shape)
    raise AssertionError(name)


_UNARY = {"exp", "expm1", "log", "log1p", "sqrt", "tanh", "logistic", "sin", "cos", "integer_pow", "square", "abs", "neg", "sign"}
_STRUCTURAL = {
    "reshape", "squeeze", "expand_dims", "broadcast_in_dim", "slice", "transpose", "copy", "copy_p", "reduce_sum",
    "rev", "concatenate", "stack", "add", "add_any", "dynamic_slice", "gather",
}  # fmt: skip
_CALLS = {
    "jit",
    "pjit",
    "closed_call",
    "core_call",
    "remat",
    "checkpoint",
    "custom_jvp_call",
    "custom_vjp_call",
    "custom_vjp_call_jaxpr",
}
_COMPARE = {"gt", "ge", "lt", "le", "eq", "ne"}


# ---------------------------------------------------------------- booleans and selection


def _bool(v) -> BoolBound:
    if isinstance(v, BoolBound):
        return v
    v = jnp.asarray(v, bool)
    return BoolBound(v, ~v)


def _compare(ctx, name, x, y, same: bool) -> BoolBound:
    if same:  # x op x, e.g. the NaN test `x != x` inside logaddexp: decided (bounds never hold NaN when they resolve)
        t = jnp.ones(jnp.shape(x.lo if isinstance(x, Bound) else x), bool)
        val = t if name in ("ge", "le", "eq") else ~t
        return BoolBound(val, ~val)
    if _is_boolish(x) or _is_boolish(y):
        a, b = _bool(x), _bool(y)
        if name not in ("eq", "ne"):
            raise BarraxError(f"bound propagation: comparison {name} of booleans is not supported")
        differ_t = (a.may_true & b.may_false) | (a.may_false & b.may_true)
        differ_f = (a.may_true & b.may_true) | (a.may_false & b.may_false)
        return BoolBound(differ_t, differ_f) if name == "ne" else BoolBound(differ_f, differ_t)
    x, y = _broadcast_same(ctx, [x, y])
    if name in ("lt", "le"):
        x, y, name = y, x, {"lt": "gt", "le": "ge"}[name]
    if name == "gt":
        return BoolBound(x.hi > y.lo, x.lo <= y.hi)
    if name == "ge":
        return BoolBound(x.hi >= y.lo, x.lo < y.hi)
    point = (x.lo == x.hi) & (y.lo == y.hi) & (x.lo == y.lo)
    overlap = (x.hi >= y.lo) & (y.hi >= x.lo)
    return BoolBound(overlap, ~point) if name == "eq" else BoolBound(~point, overlap)


def _lift_if(ctx, v) -> Bound:
    return v if isinstance(v, Bound) else _lift(ctx, v)


def _select(ctx, pred, cases) -> Any:
    if len(cases) != 2 or not _is_boolish(pred):
        if not _is_bound(pred):
            return _select_const(ctx, pred, cases)
        raise BarraxError("bound propagation: select_n with a bounded integer index is not supported")
    p = _bool(pred)
    if all(_is_boolish(c) for c in cases):
        f, t = _bool(cases[0]), _bool(cases[1])
        only_f, only_t = ~p.may_true, ~p.may_false
        mt = jnp.where(only_f, f.may_true, jnp.where(only_t, t.may_true, f.may_true | t.may_true))
        mf = jnp.where(only_f, f.may_false, jnp.where(only_t, t.may_false, f.may_false | t.may_false))
        return BoolBound(mt, mf)
    f, t = _lift_if(ctx, cases[0]), _lift_if(ctx, cases[1])
    only_f, only_t = ~p.may_true, ~p.may_false
    lo_h, hi_h = jnp.minimum(f.lo, t.lo), jnp.maximum(f.hi, t.hi)

    def pick(a, b, hull):
        return jnp.where(only_f, a, jnp.where(only_t, b, hull))

    z = jnp.zeros_like(f.al)
    return Bound(
        pick(f.lo, t.lo, lo_h),
        pick(f.hi, t.hi, hi_h),
        pick(f.al, t.al, z),
        pick(f.bl, t.bl, lo_h),
        pick(f.au, t.au, z),
        pick(f.bu, t.bu, hi_h),
    )


def _select_const(ctx, pred, cases):
    idx = jnp.asarray(pred).astype(jnp.int32)
    cs = [_lift_if(ctx, c) for c in cases]
    return Bound(*[lax.select_n(jnp.broadcast_to(idx, comp[0].shape), *comp) for comp in zip(*cs)])


# ---------------------------------------------------------------- the interpreter


def _read(env, v):
    return v.val if isinstance(v, jcore.Literal) else env[v]


def _eval_jaxpr(ctx: _Ctx, jaxpr, consts, args, dispatch=None):
    env: dict = {}
    for v, c in zip(jaxpr.constvars, consts):
        env[v] = c
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        ins = [_read(env, v) for v in eqn.invars]
        outs = _eval_eqn(ctx, eqn, ins, dispatch)
        if not eqn.primitive.multiple_results:
            outs = [outs]
        for v, o in zip(eqn.outvars, outs):
            env[v] = o
    return [_read(env, v) for v in jaxpr.outvars]


def _inner(params):
    for key in ("jaxpr", "call_jaxpr", "fun_jaxpr"):
        if key in params:
            j = params[key]
            return (j.jaxpr, j.consts) if hasattr(j, "consts") else (j, [])
    raise BarraxError(f"bound propagation: call primitive without a jaxpr: {sorted(params)}")


def _eval_eqn(ctx: _Ctx, eqn, ins, dispatch=None):
    prim, params, name = eqn.primitive, eqn.params, eqn.primitive.name
    if not any(_is_bound(x) for x in ins):
        return prim.bind(*ins, **params)  # constant folding
    if name in _CALLS:
        jaxpr, consts = _inner(params)
        return _eval_jaxpr(ctx, jaxpr, consts, ins, dispatch)
    iv = eqn.invars
    same = len(iv) >= 2 and iv[0] is iv[1] and not isinstance(iv[0], jcore.Literal)
    return (dispatch or _rule)(ctx, prim, params, same, ins)


def _rule(ctx: _Ctx, prim, params, same: bool, ins):
    """The bound rule of one primitive (not a call, not all-constant)."""
    name = prim.name
    if name in _COMPARE:
        return _compare(ctx, name, ins[0], ins[1], same)
    if name in ("and", "or", "not", "xor"):
        bs = [_bool(x) for x in ins]
        if name == "not":
            return BoolBound(bs[0].may_false, bs[0].may_true)
        a, b = bs
        if name == "and":
            return BoolBound(a.may_true & b.may_true, a.may_false | b.may_false)
        if name == "or":
            return BoolBound(a.may_true | b.may_true, a.may_false & b.may_false)
        return _compare(ctx, "ne", a, b, False)
    if name == "select_n":
        return _select(ctx, ins[0], ins[1:])
    if name == "convert_element_type":
        x = ins[0]
        new = params["new_dtype"]
        if isinstance(x, BoolBound):
            lo, hi = jnp.where(x.may_false, 0.0, 1.0), jnp.where(x.may_true, 1.0, 0.0)
            return _const_bound(ctx, lo.astype(new), hi.astype(new), lo.shape)
        if not jnp.issubdtype(new, jnp.floating):
            raise BarraxError(f"bound propagation: conversion of a bounded value to {new} is not supported")
        return Bound(*[c.astype(new) for c in x])
    if name in _UNARY:
        return _unary(ctx, name, ins[0], params)
    if name == "sub":
        return _sub(ctx, *_broadcast_same(ctx, ins))
    if name in _STRUCTURAL:
        if name in ("dynamic_slice", "gather"):
            if any(_is_bound(x) for x in ins[1:]):
                raise BarraxError(f"bound propagation: {name} with bounded indices is not supported")
            return _structural_indexed(prim, params, ins)
        args = [_lift_if(ctx, x) for x in ins] if name in ("concatenate", "stack") else _broadcast_same(ctx, ins)
        return _structural(ctx, prim, params, args)
    if name == "mul":
        x, y = ins
        target = jnp.broadcast_shapes(_shape(x), _shape(y))
        x = _broadcast_to(ctx, x, target) if _is_bound(x) else x
        y = _broadcast_to(ctx, y, target) if _is_bound(y) else y
        if same:
            return _power(ctx, x, 2)
        if not _is_bound(x):
            return _scale(ctx, y, jnp.asarray(x))
        if not _is_bound(y):
            return _scale(ctx, x, jnp.asarray(y))
        return _mul(ctx, x, y)
    if name == "div":
        target = jnp.broadcast_shapes(_shape(ins[0]), _shape(ins[1]))
        x, y = (_broadcast_to(ctx, v, target) if _is_bound(v) else v for v in ins)
        if not _is_bound(y):
            return _scale(ctx, x, 1 / jnp.asarray(y))
        r = _recip(ctx, y)
        return _scale(ctx, r, jnp.asarray(x)) if not _is_bound(x) else _mul(ctx, x, r)
    if name in ("max", "min"):
        x, y = _broadcast_same(ctx, ins)
        return _max(ctx, x, y) if name == "max" else _min(ctx, x, y)
    if name == "clamp":
        lo_c, x, hi_c = _broadcast_same(ctx, ins)
        return _min(ctx, _max(ctx, x, lo_c), hi_c)
    if name in ("reduce_max", "reduce_min"):
        return _reduce_extreme(ctx, ins[0], params["axes"], name == "reduce_max")
    if name == "rem":
        return _rem(ctx, ins[0], ins[1])
    if name == "dot_general":
        return _dot(ctx, prim, params, ins[0], ins[1])
    raise BarraxError(
        f"bound propagation: primitive {name!r} is not supported; supported: "
        + ", ".join(
            sorted(
                _UNARY
                | _STRUCTURAL
                | _COMPARE
                | {"mul", "div", "sub", "max", "min", "clamp", "dot_general", "select_n", "rem", "reduce_max", "reduce_min"}
            )
        )
    )


def _shape(v):
    return v.lo.shape if isinstance(v, Bound) else jnp.shape(v)


def _broadcast_to(ctx, v, shape):
    """Lift a constant to a `Bound` and broadcast it (weak-typed scalars meet arrays in elementwise primitives)."""
    b = _lift_if(ctx, v)
    if b.lo.shape == tuple(shape):
        return b
    d, shape = ctx.d, tuple(shape)

    def coef(a):  # (d,) + S -> (d,) + shape, aligning S with the trailing axes
        return jnp.broadcast_to(a.reshape((d,) + (1,) * (len(shape) - a.ndim + 1) + a.shape[1:]), (d,) + shape)

    return Bound(*[coef(c) if k in (2, 4) else jnp.broadcast_to(c, shape) for k, c in enumerate(b)])


def _broadcast_same(ctx, args) -> list[Bound]:
    target = jnp.broadcast_shapes(*[_shape(a) for a in args])
    return [_broadcast_to(ctx, a, target) for a in args]


def _structural_indexed(prim, params, ins):
    x, idx = ins[0], ins[1:]

    def apply(a):
        return prim.bind(a, *idx, **params)

    return Bound(apply(x.lo), apply(x.hi), jax.vmap(apply)(x.al), apply(x.bl), jax.vmap(apply)(x.au), apply(x.bu))


def _take(x: Bound, axis: int, i: int) -> Bound:
    return Bound(*[jnp.take(c, i, axis=axis + (1 if k in (2, 4) else 0)) for k, c in enumerate(x)])


def _reduce_extreme(ctx, x: Bound, axes, is_max: bool) -> Bound:
    """max/min over axes: folded pairwise (keeps the linear bounds) for small axes, by intervals otherwise."""
    axes = tuple(sorted(axes))
    size = math.prod(x.lo.shape[a] for a in axes)
    if size > 16:
        red = jnp.max if is_max else jnp.min
        lo, hi = red(x.lo, axis=axes), red(x.hi, axis=axes)
        return _const_bound(ctx, lo, hi, lo.shape)
    for axis in reversed(axes):
        parts = [_take(x, axis, i) for i in range(x.lo.shape[axis])]
        acc = parts[0]
        for p in parts[1:]:
            acc = _max(ctx, acc, p) if is_max else _min(ctx, acc, p)
        x = acc
    return x


def _rem(ctx, x, c):
    """lax.rem(x, c) for a constant c: exact (x - c k) where trunc(x / c) is constant on the box, else |r| < |c|."""
    if _is_bound(c):
        raise BarraxError("bound propagation: rem with a bounded divisor is not supported")
    c = jnp.asarray(c)
    k_lo, k_hi = jnp.trunc(x.lo / c), jnp.trunc(x.hi / c)
    same = k_lo == k_hi
    shifted = _add(ctx, x, _lift(ctx, jnp.broadcast_to(-c * k_lo, x.lo.shape)))
    ac = jnp.abs(c)
    lo = jnp.where(x.lo >= 0, 0.0, -ac)
    hi = jnp.where(x.hi <= 0, 0.0, ac)
    hull = _const_bound(ctx, lo, hi, x.lo.shape)
    return Bound(*[jnp.where(same, a, b) for a, b in zip(shifted, hull)])


# ---------------------------------------------------------------- public API


def bounds(fn: Callable, lo: jax.Array, hi: jax.Array, *, linear: bool = True) -> Any:
    """Bounds on `fn(x)` for every `x` in the box `[lo, hi]` (1-D, float32): a pytree of `Bound` like fn's output.

    `linear=False` gives plain interval bound propagation. Jittable and vmappable over boxes.
    """
    lo, hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    if lo.ndim != 1 or lo.shape != hi.shape:
        raise BarraxError(f"bounds: lo and hi must be 1-D of the same shape, got {lo.shape} and {hi.shape}")
    d = lo.shape[0]
    closed, out_tree = jax.make_jaxpr(fn, return_shape=True)(jax.ShapeDtypeStruct((d,), jnp.float32))
    ctx = _Ctx((hi - lo) / 2)
    centre = (lo + hi) / 2
    eye = jnp.eye(d, dtype=jnp.float32) if linear else jnp.zeros((d, d), jnp.float32)
    x = Bound(lo, hi, eye, centre if linear else lo, eye, centre if linear else hi)
    outs = _eval_jaxpr(ctx, closed.jaxpr, closed.consts, [x])
    outs = [o if _is_bound(o) else _lift(ctx, o) for o in outs]
    return jax.tree.unflatten(jax.tree.structure(out_tree), outs)


_RULES: dict = {}


def _batched_dispatch(ctx: _Ctx, prim, params, same, ins):
    """Apply one primitive's rule to a batch of boxes with a jitted, vmapped rule, compiled once per signature.

    Interpreting the jaxpr in Python and jitting each rule separately keeps compile times small: one jit of the
    whole propagated program (tens of thousands of scalar ops) takes minutes to compile on CPU.
    """
    kinds = tuple("B" if isinstance(x, Bound) else "b" if isinstance(x, BoolBound) else "C" for x in ins)
    try:
        key = (prim, tuple(sorted(params.items())), same, kinds)
        hash(key)
    except TypeError:
        key = None
    fn = _RULES.get(key) if key is not None else None
    if fn is None:

        def one(radius, *xs):
            return _rule(_Ctx(radius), prim, params, same, list(xs))

        fn = jax.jit(jax.vmap(one, in_axes=(0,) + tuple(None if k == "C" else 0 for k in kinds)))
        if key is not None:
            _RULES[key] = fn
    return fn(ctx.radius, *ins)


def batched_bounds(fn: Callable, lo, hi, *, linear: bool = True) -> Any:
    """`bounds` for a batch of boxes `lo`, `hi` of shape (B, d), evaluated primitive by primitive (not traceable).

    Each primitive's rule is jitted and vmapped over the batch once per signature, so a new batch of the same
    size runs without compiling. Returns batched `Bound`s (a leading B axis on every component).
    """
    lo, hi = jnp.asarray(lo, jnp.float32), jnp.asarray(hi, jnp.float32)
    if lo.ndim != 2 or lo.shape != hi.shape:
        raise BarraxError(f"batched_bounds: lo and hi must be (B, d) of the same shape, got {lo.shape} and {hi.shape}")
    n, d = lo.shape
    closed, out_tree = jax.make_jaxpr(fn, return_shape=True)(jax.ShapeDtypeStruct((d,), jnp.float32))
    ctx = _Ctx((hi - lo) / 2)
    eye = jnp.broadcast_to(jnp.eye(d, dtype=jnp.float32) * linear, (n, d, d))
    x = Bound(lo, hi, eye, (lo + hi) / 2 if linear else lo, eye, (lo + hi) / 2 if linear else hi)
    outs = _eval_jaxpr(ctx, closed.jaxpr, closed.consts, [x], _batched_dispatch)
    lifted = []
    for o in outs:
        if not _is_bound(o):
            one = _lift(_Ctx(ctx.radius[0]), o)
            o = Bound(*[jnp.broadcast_to(c, (n,) + c.shape) for c in one])
        lifted.append(o)
    return jax.tree.unflatten(jax.tree.structure(out_tree), lifted)


def interval(fn: Callable, lo: jax.Array, hi: jax.Array, *, linear: bool = True) -> tuple[jax.Array, jax.Array]:
    """`(lower, upper)` arrays bounding `fn(x)` (one array output) over the box `[lo, hi]`."""
    b = bounds(fn, lo, hi, linear=linear)
    if not isinstance(b, Bound):
        raise BarraxError("interval: fn must return a single array")
    return b.lo, b.hi
