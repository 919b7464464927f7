"""``tune``: fit noise parameters by gradient on a batch of runs (optimistix minimiser).

The objective is the mean over the batch of ``loss(params, run)``, with ``params`` any
pytree of unconstrained floats (normally ``log sigma``) and ``data`` a pytree whose leaves
have a leading batch axis (``jax.vmap`` of a simulator). The gradient goes through
whatever the loss does: the SAM solve by implicit differentiation
(:func:`jaxsam.tuning.implicit_solve`), or an EKF ``lax.scan`` by plain reverse mode.

The optimiser is stepped by hand (``solver.init`` / ``step`` / ``terminate``, each step one
jit-compiled call), so progress is printed and the parameters are recorded per iteration.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

__all__ = ["TuneResult", "tune", "batch_loss", "batch_value_and_grad"]


class TuneResult(NamedTuple):
    """Result of :func:`tune`.

    Attributes:
        params: the fitted parameters (same pytree as ``params0``).
        history: list of parameter pytrees, one per iteration (``history[0] = params0``).
        losses: ``(len(history),)`` objective at each recorded iteration (numpy).
        num_steps: optimiser steps taken.
        converged: whether the optimiser's termination test passed, or the loss fell by
            less than ``ftol`` over the last ``patience`` steps (one of them accepted).
        seconds: wall time of the optimisation (s), compile included.
        value_and_grad: ``params -> (mean loss, its gradient)`` over the batch, the compiled
            function the fit used (:func:`batch_value_and_grad`): for more evaluations
            (standard errors) without another compile.
    """

    params: object
    history: list
    losses: np.ndarray
    num_steps: int
    converged: bool
    seconds: float
    value_and_grad: Callable = None


def _batch_size(batch_size):
    if batch_size == "auto":
        return 1 if jax.default_backend() == "cpu" else None
    if batch_size is not None and (not isinstance(batch_size, int) or batch_size < 1):
        raise ValueError(f"tune: batch_size must be None, 'auto' or an int >= 1, got {batch_size!r}")
    return batch_size


def batch_loss(loss: Callable, params, data, batch_size=None):
    """``mean_b loss(params, data[b])`` over the leading batch axis of ``data``.

    ``batch_size=None``: one ``jax.vmap`` over the batch (every run's solver loops then run to
    the slowest run's count: right for accelerators); an int ``k``: ``lax.map`` over the batch,
    ``k`` runs vmapped at a time (``1``: one after another, the fastest on CPU);
    ``"auto"``: 1 on CPU, else ``None``.
    """
    batch_size = _batch_size(batch_size)
    if batch_size is None:
        return jnp.mean(jax.vmap(loss, in_axes=(None, 0))(params, data))
    vals = jax.lax.map(lambda d: loss(params, d), data, batch_size=None if batch_size == 1 else batch_size)
    return jnp.mean(vals)


def _value_with_gradient(f: Callable, y):
    """``f(y)`` whose forward-mode derivative is computed once by reverse mode.

    optimistix's quasi-Newton ``step`` linearises the objective and transposes the linear
    map for the gradient; through a loss with implicit derivatives (the SAM solve) that
    makes a larger program than one value-and-gradient. Here the primal computes
    ``jax.value_and_grad(f)`` and the tangent is ``<grad, dy>`` (first-order use only: no
    Hessian-vector products). ``jaxsam tune --quick`` from an empty compilation cache:
    125 s -> 111 s on one idle core, the same iterates.
    """
    @jax.custom_jvp
    def g(y):
        return f(y)

    @g.defjvp
    def g_jvp(primals, tangents):
        (y,), (dy,) = primals, tangents
        value, grad = jax.value_and_grad(f)(y)
        dot = sum(jnp.vdot(a, b) for a, b in zip(jax.tree.leaves(grad), jax.tree.leaves(dy)))
        return value, dot

    return g(y)


def batch_value_and_grad(loss: Callable, data, batch_size="auto") -> Callable:
    """``params -> (mean_b loss(params, data[b]), its gradient)``, compiled once.

    ``batch_size=1`` (``"auto"`` on CPU): one ``jax.jit(jax.value_and_grad(loss))`` of a
    *single* run, called run by run and averaged on the host. Its program is the loss of one
    run, not a ``lax.map`` over the batch with its reverse pass: ``jaxsam tune --quick``
    (4 runs) compiles it in about two thirds of the CPU time of the mapped batch's gradient.
    Otherwise (``None`` or ``k > 1``): ``jax.value_and_grad`` of :func:`batch_loss`.
    """
    batch_size = _batch_size(batch_size)
    if batch_size != 1:
        vg_batch = jax.jit(jax.value_and_grad(lambda p, d: batch_loss(loss, p, d, batch_size)))
        return lambda p: vg_batch(p, data)
    vg = jax.jit(jax.value_and_grad(loss))
    host = jax.tree.map(np.asarray, data)      # slicing on the host compiles nothing
    n = int(np.shape(jax.tree.leaves(host)[0])[0])
    runs = [jax.device_put(jax.tree.map(lambda x, i=i: x[i], host)) for i in range(n)]

    def value_and_grad(p):
        outs = [vg(p, r) for r in runs]
        value = np.mean([np.asarray(v) for v, _ in outs])
        grad = jax.tree.map(lambda *g: np.mean(np.stack([np.asarray(x) for x in g]), 0), *[g for _, g in outs])
        return jnp.asarray(value), jax.tree.map(jnp.asarray, grad)

    return value_and_grad


@jax.custom_jvp
def _given(y, f, g):
    """``f``, a loss already evaluated at ``y``, whose derivative at ``y`` is ``g``."""
    return f


@_given.defjvp
def _given_jvp(primals, tangents):
    _, f, g = primals
    dy = tangents[0]
    return f, sum(jnp.vdot(a, b) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(dy)))


def _fn_given(y, args):
    f, g = args
    return _given(y, f, g), None


def _given_args(vg, y):
    f, g = vg(y)
    return jnp.asarray(f, dtype=jnp.float64), g


def _check(params0, data):
    leaves = jax.tree.leaves(params0)
    if not leaves:
        raise ValueError("tune: params0 has no array leaves")
    for x in leaves:
        a = np.asarray(x)
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"tune: params0 leaves must be floats, got {a.dtype}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"tune: params0 has a non-finite value {a} (log sigma of a sigma <= 0?)")
    sizes = {np.shape(x)[0] if np.ndim(x) else None for x in jax.tree.leaves(data)}
    if None in sizes or len(sizes) != 1:
        raise ValueError(f"tune: every data leaf needs the same leading batch axis, got sizes {sizes}")


#: Rejected optimiser steps in a row after which :func:`tune` restarts the quasi-Newton model.
RESTART_AFTER = 6


def tune(loss: Callable, params0, data, *, solver=None, max_steps: int = 100,
         verbose: bool = True, print_fn: Callable = print, names=None,
         batch_size="auto", ftol: float = 1e-6, patience: int = 10) -> TuneResult:
    """Minimise ``mean_b loss(params, data[b])`` from ``params0`` with an optimistix minimiser.

    Args:
        loss: ``loss(params, run) -> scalar``, differentiable in ``params`` (e.g.
            :func:`jaxsam.tuning.csam_laplace_loss`).
        params0: initial parameters (pytree of float arrays; ``log sigma``).
        data: a batch of runs (leaves with a leading batch axis).
        solver: an ``optx.AbstractMinimiser`` (default ``optx.BFGS(rtol=1e-6, atol=1e-8)``).
        max_steps: optimiser steps at most.
        verbose: print one line per step (loss, parameters) with ``print_fn``.
        names: labels for the flattened parameters in the progress lines.
        batch_size: how the batch is evaluated (:func:`batch_loss`; default ``"auto"``).
        ftol, patience: also converged when the loss fell by less than ``ftol`` (relative
            to ``max(|loss|, 1)``) over the last ``patience`` steps, one of them accepted
            (as Ceres's function tolerance): at a flat optimum BFGS's own test can wait on
            steps it keeps rejecting (the vertical EKF's loss (c): the sigmas fixed to 1e-4
            from step 40, not converged by its test at step 150).

    Raises:
        ValueError: non-float or non-finite ``params0``, or data without a common batch axis.
    """
    _check(params0, data)
    batch_size = _batch_size(batch_size)
    solver = optx.BFGS(rtol=1e-6, atol=1e-8) if solver is None else solver
    params0 = jax.tree.map(lambda x: jnp.asarray(x, dtype=jnp.float64), params0)

    def fn(y, args):
        return _value_with_gradient(lambda p: batch_loss(loss, p, args, batch_size), y), None

    options, tags = {}, frozenset()
    f_struct = jax.ShapeDtypeStruct((), jnp.float64)
    t0 = time.perf_counter()
    state = solver.init(fn, params0, data, options, f_struct, None, tags)
    # quasi-Newton / gradient-descent states say where the next step evaluates (``y_eval``):
    # the loss and its gradient are then computed there by one separately compiled function
    # (:func:`batch_value_and_grad`, also the result's ``value_and_grad``) and handed to
    # the step, whose compiled program holds no loss at all
    given = hasattr(state, "y_eval") and hasattr(state, "f_info")
    vg = batch_value_and_grad(loss, data, batch_size)
    if given:
        fn = _fn_given
        state = solver.init(fn, params0, None, options, f_struct, None, tags)
    step = eqx.filter_jit(lambda y, state, args: solver.step(fn, y, args, options, state, tags))
    term = eqx.filter_jit(lambda y, state, args: solver.terminate(fn, y, args, options, state, tags))
    value = eqx.filter_jit(lambda y, args: fn(y, args)[0])
    y = params0
    history, losses = [params0], [None]
    flat = lambda p: np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(p)])  # noqa: E731

    def step_args(state):
        return _given_args(vg, state.y_eval) if given else data

    def first_loss(y1, state1):
        # optimistix's quasi-Newton first step evaluates (and accepts) params0 itself: its
        # loss is in the state, so the forward loss need not be compiled apart
        same = all(bool(np.array_equal(a, b)) for a, b in zip(jax.tree.leaves(y1), jax.tree.leaves(params0)))
        if same and hasattr(state1, "f_info"):
            f0 = float(state1.f_info.f)
        else:
            f0 = float(vg(params0)[0]) if given else float(value(params0, data))
        if verbose:
            print_fn(f"tune: step 0 loss {f0:.6g} params {np.array2string(flat(params0), precision=4)}")
        return f0

    done, n, stuck, restarted, moves = False, 0, 0, False, []
    if max_steps < 1:
        losses[0] = first_loss(None, None)
    while n < max_steps:
        args = step_args(state)
        y, state, _ = step(y, state, args)
        n += 1
        if n == 1:
            losses[0] = first_loss(y, state)
        done, result = term(y, state, args)
        done = bool(done)
        # ``y`` is the last accepted point; the loss there is in the state
        f = float(state.f_info.f) if hasattr(state, "f_info") else float(value(y, args))
        # a quasi-Newton model gone indefinite (the Laplace loss is not convex) leaves BFGS
        # rejecting every trial point: after RESTART_AFTER rejections in a row, start its
        # model again (identity) from the last accepted point; once only until a step is
        # accepted: the restarted model's line search must be left to backtrack (restarting
        # it every RESTART_AFTER rejections cut each search short, and on a loss whose
        # curvature is large against 1 no step was ever accepted: the fit stalled, at the
        # vertical EKF's optimum within 1e-5 of the loss, or at its start)
        moved = any(not np.array_equal(np.asarray(a), np.asarray(b))
                    for a, b in zip(jax.tree.leaves(y), jax.tree.leaves(history[-1])))
        stuck = 0 if moved else stuck + 1
        restarted = restarted and not moved
        if stuck >= RESTART_AFTER and not done and not restarted:
            state, stuck, restarted = solver.init(fn, y, args, options, f_struct, None, tags), 0, True
            if verbose:
                print_fn(f"tune: step {n}: {RESTART_AFTER} rejected steps in a row, quasi-Newton model restarted")
        history.append(y)
        losses.append(f)
        if verbose:
            names_txt = "" if names is None else " (" + ", ".join(names) + ")"
            print_fn(f"tune: step {n} loss {f:.8g} params{names_txt} {np.array2string(flat(y), precision=4)}"
                     f" {time.perf_counter() - t0:.1f}s")
        moves.append(moved)
        if not done and n > patience and any(moves[-patience:]) \
                and losses[-1 - patience] - f <= ftol * max(abs(f), 1.0):
            done = True
            if verbose:
                print_fn(f"tune: the loss fell by less than {ftol:g} (relative) over the last "
                         f"{patience} steps: converged")
        if done:
            break
    return TuneResult(y, history, np.asarray(losses), n, done, time.perf_counter() - t0, vg)
