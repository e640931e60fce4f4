"""FLOPs counted on a program's jaxpr (`count_flops`), and the check of why (`check_flop_counting`).

XLA's `compiled.cost_analysis()` counts the body of a `while` loop (a scan) once, not times its
trip count; everything the benchmark measures is scans (decisions, hops, route updates, the
instruction LSTM), so its FLOPs are counted here instead: scan bodies times their length,
`while` bodies times a trip count the caller measures. Not jittable.
"""
from __future__ import annotations

import math
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.harness import xla_cost

__all__ = ["check_flop_counting", "count_flops"]

_ELEMENTWISE = frozenset(
    "add sub mul div rem max min neg abs sign floor ceil round exp exp2 log log1p expm1 tanh logistic "
    "sin cos tan atan2 asin acos atan sinh cosh asinh acosh atanh sqrt rsqrt cbrt pow integer_pow "
    "square erf erfc erf_inv lgamma digamma is_finite nextafter select_n clamp eq ne lt le gt ge and or "
    "not xor shift_left shift_right_logical shift_right_arithmetic population_count".split()
)
_REDUCTIONS = frozenset(
    "reduce_sum reduce_max reduce_min reduce_prod reduce_and reduce_or argmax argmin cumsum cummax "
    "cummin cumprod cumlogsumexp reduce_precision".split()
)


def _size(aval) -> int:
    return int(np.prod(aval.shape)) if hasattr(aval, "shape") else 1


def _sub_jaxprs(value) -> list:
    if isinstance(value, jax.extend.core.ClosedJaxpr):
        return [value.jaxpr]
    if isinstance(value, jax.extend.core.Jaxpr):
        return [value]
    if isinstance(value, (tuple, list)):
        return [j for v in value for j in _sub_jaxprs(v)]
    return []


def _count(jaxpr, totals: dict[str, float], weight: float) -> None:
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            (lc, _rc), (lb, _rb) = eqn.params["dimension_numbers"]
            lhs, rhs = (v.aval.shape for v in eqn.invars)
            batch = int(np.prod([lhs[i] for i in lb]))
            contract = int(np.prod([lhs[i] for i in lc]))
            lhs_free = int(np.prod(lhs)) // max(batch * contract, 1)
            rhs_free = int(np.prod(rhs)) // max(batch * contract, 1)
            totals["dot"] += weight * 2.0 * batch * contract * lhs_free * rhs_free
        elif name in _ELEMENTWISE:
            totals["elementwise"] += weight * sum(_size(v.aval) for v in eqn.outvars)
        elif name in _REDUCTIONS:
            totals["elementwise"] += weight * sum(_size(v.aval) for v in eqn.invars)
        if name == "scan":
            _count(eqn.params["jaxpr"].jaxpr, totals, weight * eqn.params["length"])
        elif name == "while":
            totals["while_loops"] += 1  # trip count unknown: `while_trips` (default once), flagged
            for key in ("cond_jaxpr", "body_jaxpr"):
                _count(eqn.params[key].jaxpr, totals, weight * totals["while_trips"])
        elif name == "cond":
            branch_totals = []
            for branch in eqn.params["branches"]:
                t = {"dot": 0.0, "elementwise": 0.0, "while_loops": 0, "while_trips": totals["while_trips"]}
                _count(branch.jaxpr, t, weight)
                branch_totals.append(t)
            worst = max(branch_totals, key=lambda t: t["dot"] + t["elementwise"])
            for k in ("dot", "elementwise", "while_loops"):
                totals[k] += worst[k]
        else:
            for value in eqn.params.values():
                for sub in _sub_jaxprs(value):
                    _count(sub, totals, weight)


def count_flops(fn: Callable, *args, while_trips: float = 1.0) -> dict[str, float]:
    """FLOPs of `fn(*args)` counted on its jaxpr, scan bodies times their trip count.

    A dot_general counts 2 * batch * contracted * free_lhs * free_rhs; elementwise ops one per
    output element, reductions one per input element (as XLA's HloCostAnalysis); data movement
    (gathers, scatters, slices, broadcasts) none. A `cond` counts its costliest branch; a
    `while` loop (trip count unknown to the jaxpr) counts its body `while_trips` times (the
    caller's measured mean; once by default) and is reported in `while_loops`.

    Returns:
      {"total", "dot", "elementwise", "while_loops", "while_trips"}.
    """
    closed = jax.make_jaxpr(fn)(*args)
    totals = {"dot": 0.0, "elementwise": 0.0, "while_loops": 0, "while_trips": while_trips}
    _count(closed.jaxpr, totals, 1.0)
    totals["total"] = totals["dot"] + totals["elementwise"]
    return totals


def check_flop_counting() -> dict[str, Any]:
    """Does XLA's cost analysis multiply a scan body by its trip count? And does `count_flops`
    agree with XLA on loop-free code? (A 64 x 64 matmul chain, scanned 1 and 10 times.)"""
    x = jnp.ones((64, 64), jnp.float32)

    def chain(length):
        def f(x):
            return jax.lax.scan(lambda c, _: (jnp.tanh(c @ x), None), x, None, length=length)[0]
        return f

    out = {}
    for length in (1, 10):
        compiled = jax.jit(chain(length)).lower(x).compile()
        out[f"scan{length}"] = {"xla_flops": xla_cost(compiled)["flops"],
                                "counted": count_flops(chain(length), x)["total"]}
    once = math.isclose(out["scan10"]["xla_flops"], out["scan1"]["xla_flops"], rel_tol=0.01)
    out["xla_counts_loop_body_once"] = bool(once)
    return out
