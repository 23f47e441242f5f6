"""Balance of the sustained pose: Gauss-Newton, then bound-constrained BFGS, over ten DOF (Section IV).

The rules may leave the character out of balance.  The search moves the projected centre of mass
``COM_cur`` toward ``COM_des`` (a look-ahead mocap frame's COM shifted toward the threat to brace for
impact) while keeping what the rules did, by minimising

    err_total = err_bal + err_handPos + err_torsoOrient + err_pelvisHt + err_footPos      (Eq. 1)

over the pelvis position (3) and the seven rule control terms (lean, turn, recoil, reach L/R,
swivel L/R).  The legs are two IK chains with the feet fixed (see :class:`.pose.PointRig`).

Choices the paper leaves open, stated here:

* Each term is a squared distance so that the sum is smooth for BFGS: ``err_bal`` is the squared
  horizontal (ground-plane) distance between the COMs in metres (balance is about the projection;
  the height is held by ``err_pelvisHt``), ``err_handPos`` the squared wrist displacements in metres,
  ``err_torsoOrient`` ``sum(3 - trace(R_rule^T R))`` over the torso bones (about the squared angle),
  ``err_pelvisHt`` the squared pelvis height change in metres, ``err_footPos`` the squared foot point
  displacements in metres (zero while the leg IK reaches).
* Weights (:data:`WEIGHTS`) make one centimetre of balance error cost as much as about three of hand
  displacement; the control terms stay within 0..1 (L-BFGS-B's bounds; a penalty beyond them is only a
  guard).
* The gradient is a forward difference evaluated for all ten coordinates in one batch (the pose model
  is vectorised, so 11 candidates cost about as much as one); the batch also gives the residuals'
  Jacobian.  **Our choice:** since Eq. (1) is a sum of squares, projected Gauss-Newton steps come first
  (2-3 evaluations for a typical threat), then scipy's L-BFGS-B (BFGS with the control terms' 0..1
  bounds) on coordinates scaled by the Gauss-Newton Hessian's diagonal: it confirms at once where
  Gauss-Newton has converged, and otherwise goes on until an iteration gains less than :data:`FTOL` of
  the objective.  The bounds replace a penalty whose kink made plain BFGS crawl along a bound for 15-35
  evaluations on large threats; the median is now 3-4 evaluations of the pose model (see :func:`balance`).
* The legs are kept in reach (the body is lowered where a leg could not reach its fixed ankle), so
  the feet do not move at all; ``err_footPos`` stays as a guard.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

#: Weights of Eq. (1)'s terms (the paper sums them; their units differ, so we weigh them).
WEIGHTS: dict[str, float] = {"bal": 100.0, "handPos": 10.0, "torsoOrient": 1.0, "pelvisHt": 20.0,
                             "footPos": 1000.0}
#: Pelvis offsets are optimised in units of this many metres (keeps the problem well scaled).
PELVIS_SCALE_M: float = 0.1
#: Penalty weight for control terms leaving 0..1 (a guard: the search keeps them in bounds).
BOUND_WEIGHT: float = 100.0
#: Weight of a pull of the control terms toward the rules' values.  Recoil and swivel barely move the
#: wrists or the torso, so without it they would be free directions of Eq. (1) and the search would
#: wander along them.  It also keeps what the rules protect: where the desired COM is out of reach, a
#: weak pull (0.05) let the search trade the clavicles' shrug or a beach ball's far reach for a sliver of
#: balance (a medicine ball then shrugged less than a beach ball; the search that stopped early hid it).
CONTROL_WEIGHT: float = 0.2
#: The search stops when one BFGS iteration lowers Eq. (1) by less than this fraction of its value.
FTOL: float = 1e-2


@dataclass
class Targets:
    """What the balance search holds on to: the rule pose and the desired COM (world units)."""

    com_des: np.ndarray            # (3,)
    wrists: dict[str, np.ndarray]  # side -> (3,) rule-pose wrist positions
    torso: np.ndarray              # (T, 3, 3) rule-pose world rotation deltas of the torso bones
    pelvis_z: float


@dataclass
class BalanceResult:
    """Outcome of :func:`balance`."""

    x: np.ndarray
    iterations: int
    evaluations: int
    success: bool
    message: str
    errors_before: dict[str, float] = field(default_factory=dict)
    errors_after: dict[str, float] = field(default_factory=dict)


def _torso_residual(torso: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """(K, 3T) twice the vector part of each torso bone's rotation ``deltas`` (K, T, 3, 3) relative to the
    rule pose's ``torso`` (T, 3, 3): its squared norm is ``3 - trace``, about the squared angle."""
    rel = np.einsum("tji,ktjl->ktil", torso, deltas)
    w = np.sqrt(np.maximum(1.0 + np.einsum("ktii->kt", rel), 1e-12))            # 2 cos(angle / 2)
    skew = (rel - rel.swapaxes(-1, -2))[..., [2, 0, 1], [1, 2, 0]]              # 2 sin(angle) axis
    return (skew / w[..., None]).reshape(len(deltas), -1)


def rule_residuals(pose, targets: Targets, metres_per_unit: float) -> dict[str, np.ndarray]:
    """The residual vectors (K, R_i) of Eq. (1)'s five terms for a :class:`.rulerig.RulePose`, in metres
    and (about) radians.

    Each term of Eq. (1) is the sum of squares of its residuals: the COM's horizontal offset, the wrist
    offsets, twice the vector part of each torso bone's rotation relative to the rule pose (its squared
    norm is ``3 - trace``, about the squared angle), the pelvis height change and the foot offsets.

    The feet move rigidly with their ankles, so each foot's contact points share one offset: its
    residual is that offset times the square root of the number of points (the same sum of squares and
    the same Gauss-Newton Hessian as one residual per point).
    """
    mpu = metres_per_unit
    k = len(pose.com)
    bal = (pose.com[:, :2] - targets.com_des[None, :2]) * mpu
    hand = [(w - targets.wrists[side][None]) * mpu for side, w in pose.wrists.items()]
    pel = ((pose.pelvis_z - targets.pelvis_z) * mpu)[:, None]
    foot = (pose.feet * pose.feet_weight).reshape(k, -1)
    return {"bal": bal, "handPos": np.concatenate(hand, axis=1) if hand else np.zeros((k, 0)),
            "torsoOrient": _torso_residual(targets.torso, pose.torso), "pelvisHt": pel, "footPos": foot}


_SQRT_WEIGHTS = {key: float(np.sqrt(w)) for key, w in WEIGHTS.items()}
_SQRT_BOUND = float(np.sqrt(BOUND_WEIGHT))
_SQRT_CONTROL = float(np.sqrt(CONTROL_WEIGHT))


def _stack(res: dict[str, np.ndarray], controls: np.ndarray, controls0: np.ndarray) -> np.ndarray:
    """All weighted residuals (K, R): Eq. (1)'s terms, the bound penalty and the pull to the rules."""
    parts = [_SQRT_WEIGHTS[key] * r for key, r in res.items()]
    over = np.maximum(controls - 1.0, 0.0) + np.maximum(-controls, 0.0)
    parts.append(_SQRT_BOUND * over)
    parts.append(_SQRT_CONTROL * (controls - controls0[None]))
    return np.concatenate(parts, axis=1)


def _terms(res: dict[str, np.ndarray]) -> dict[str, float]:
    return {key: float(np.sum(r[0] ** 2)) for key, r in res.items()}


def _gauss_newton_step(x: np.ndarray, r: np.ndarray, h: np.ndarray,
                       box: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, float, np.ndarray]:
    """One projected Gauss-Newton step from ``x`` given the weighted residuals ``r`` (1 + n, R) at ``x``
    and at its forward steps ``h`` (n,): the new point (inside ``box``, (lower, upper): the control terms
    in 0..1, the pelvis within its reach), the sum of squares the linear model predicts there, and the
    Gauss-Newton Hessian ``J^T J`` (n, n).

    A coordinate the step pushes past a bound is held on it and the others are solved again with it
    held (one active-set pass), so a term at the end of its range does not drag the rest off course.
    """
    lo, hi = box
    n = len(x)
    jac = ((r[1:n + 1] - r[:1]) / h[:, None]).T       # (R, n)
    hess = jac.T @ jac
    grad = jac.T @ r[0]

    def solve(hm: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        w, v = np.linalg.eigh(hm)
        w = np.maximum(w, 1e-6 * max(float(w.max()), 1e-12))
        return -(v / w) @ (v.T @ rhs)

    new = np.clip(x + solve(hess, grad), lo, hi)
    held = ((new <= lo) & (grad > 0.0)) | ((new >= hi) & (grad < 0.0))
    if held.any() and not held.all():
        free = ~held
        step = np.zeros(n)
        step[held] = new[held] - x[held]
        step[free] = solve(hess[np.ix_(free, free)], grad[free] + hess[np.ix_(free, held)] @ step[held])
        new = np.clip(x + step, lo, hi)
    model = r[0] + jac @ (new - x)
    return new, float(model @ model), hess


class _Evaluations:
    """Eq. (1)'s residuals for :func:`balance`: one batch of the pose model per centre (the centre and its
    forward steps in all coordinates), counted, with the terms at each centre kept for reuse."""

    def __init__(self, evaluate: Callable[[np.ndarray], dict[str, np.ndarray]], x0: np.ndarray,
                 eps: float) -> None:
        self.evaluate, self.eps = evaluate, eps
        self.n, self.c0 = len(x0), x0[3:]
        self.count = 0
        self.seen: dict[bytes, dict[str, np.ndarray]] = {}

    def batch(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The weighted residuals (1 + n, R) at ``x`` and at its forward steps, and the steps (n,).

        A control term within ``eps`` of its upper bound steps backwards: the pose model clips the
        controls to 0..1, so a step past 1 would see no change and hide the term from the search.
        """
        eps = self.eps
        h = np.full(self.n, eps)
        h[3:] = np.where(x[3:] + eps > 1.0, -eps, eps)
        xs = np.vstack([x[None], x[None] + np.diag(h)])
        self.count += 1
        terms = self.evaluate(xs)
        self.seen[np.asarray(x, float).tobytes()] = {k: v[:1] for k, v in terms.items()}
        return _stack(terms, xs[:, 3:], self.c0), h

    def terms_at(self, x: np.ndarray) -> dict[str, float]:
        """Each term's value at ``x`` (from its batch where it had one)."""
        hit = self.seen.get(np.asarray(x, float).tobytes())
        return _terms(hit if hit is not None else self.evaluate(np.asarray(x, float)[None]))


@dataclass
class _Start:
    """Where Gauss-Newton left the search: the best point, its residuals and steps, Eq. (1) there, the
    Gauss-Newton Hessian there and the number of steps taken."""

    x: np.ndarray
    r: tuple[np.ndarray, np.ndarray]
    f: float
    hess: np.ndarray
    steps: int


def _gauss_newton(ev: _Evaluations, x0: np.ndarray, max_steps: int,
                  box: tuple[np.ndarray, np.ndarray]) -> _Start:
    """Projected Gauss-Newton steps from the rule pose while each lowers Eq. (1) by at least :data:`FTOL`
    of its value (and the model predicts that much)."""
    r, h = ev.batch(x0)
    best = {"x": x0, "r": (r, h), "f": float(np.sum(r[0] ** 2))}
    steps = 0
    hess = None
    for _ in range(max_steps):
        x_new, predicted, hess = _gauss_newton_step(best["x"], *best["r"], box)
        if best["f"] - predicted <= FTOL * best["f"]:
            break                                       # the model expects less than FTOL
        r, h = ev.batch(x_new)
        f_new = float(np.sum(r[0] ** 2))
        if f_new >= best["f"]:
            break                                       # a kink: BFGS's line search takes over
        gain = best["f"] - f_new
        best = {"x": x_new, "r": (r, h), "f": f_new}
        steps += 1
        hess = None
        if gain <= FTOL * f_new:
            break
    if hess is None:
        hess = _gauss_newton_step(best["x"], *best["r"], box)[2]
    return _Start(best["x"], best["r"], best["f"], hess, steps)


class _Scaled:
    """Eq. (1) and its gradient on coordinates ``y = x * scale`` for L-BFGS-B, the first point's batch
    reused (keyed on the optimiser's own coordinates)."""

    def __init__(self, ev: _Evaluations, start: _Start, scale: np.ndarray) -> None:
        self.ev, self.scale = ev, scale
        self.first = start.x * scale
        self.cache = {self.first.tobytes(): start.r}

    def __call__(self, y: np.ndarray) -> tuple[float, np.ndarray]:
        hit = self.cache.pop(np.asarray(y, float).tobytes(), None)
        r, h = hit if hit is not None else self.ev.batch(y / self.scale)
        tot = np.sum(r * r, axis=1)
        return float(tot[0]), (tot[1:self.ev.n + 1] - tot[0]) / h / self.scale


class _StopWhenFlat:
    """L-BFGS-B's callback: stop once an iteration gains less than :data:`FTOL` of Eq. (1) (a relative
    tolerance: L-BFGS-B's own ftol is absolute below 1)."""

    def __init__(self, f: float) -> None:
        self.f, self.stalled = f, False

    def __call__(self, intermediate_result) -> None:
        f = float(intermediate_result.fun)
        if self.f - f <= FTOL * max(f, 1e-12):
            self.stalled = True
            raise StopIteration
        self.f = f


def _gained_nothing(stop: _StopWhenFlat, res) -> bool:
    return stop.f - float(res.fun) <= FTOL * max(abs(float(res.fun)), 1e-12)


def _bfgs(ev: _Evaluations, start: _Start, max_iter: int,
          box: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, int, object, _StopWhenFlat]:
    """L-BFGS-B from Gauss-Newton's point on coordinates scaled by the Hessian's diagonal; returns the
    point, the iterations in all, scipy's result and the stopping callback."""
    n = ev.n
    diag = np.diag(start.hess)
    scale = np.sqrt(np.maximum(diag, 1e-6 * max(float(diag.max()), 1e-12)))
    fun = _Scaled(ev, start, scale)
    y_first = fun.first
    stop = _StopWhenFlat(start.f)
    # In the scaled coordinates the Hessian is about the identity, so a projected gradient g predicts a
    # gain of about |g|^2 / 2 <= n max|g|^2 / 2: below FTOL of Eq. (1) when max|g| is below this.
    gtol = float(np.sqrt(2.0 * FTOL * start.f / n))
    bounds = [(None if not np.isfinite(a) else a * s, None if not np.isfinite(b) else b * s)
              for a, b, s in zip(*box, scale, strict=True)]
    x, nit = start.x, start.steps
    for _attempt in range(3):
        res = minimize(fun, y_first if x is start.x else x * scale, jac=True, method="L-BFGS-B",
                       bounds=bounds, callback=stop,
                       options={"maxiter": max_iter, "gtol": gtol, "ftol": 1e-12})
        nit += int(res.nit)
        if np.array_equal(res.x, y_first):
            x = start.x                   # (the very point evaluated, not its rounded round trip)
        elif float(res.fun) <= start.f:   # never worse than where the search started
            x = res.x / scale
        # An abnormal end of the line search (status 2): no lower Eq. (1) along the search direction.
        # The objective has kinks (legs at full stretch, an arm at the end of its reach, a control term
        # on its bound) where the optimum often sits, so the gradient need not vanish there.  When the
        # line search still gained something, the search starts again from there (a fresh BFGS memory).
        if int(getattr(res, "status", 0)) == 2 and not stop.stalled and not _gained_nothing(stop, res):
            stop.f = float(res.fun)
            continue
        break
    return x, nit, res, stop


def balance(evaluate: Callable[[np.ndarray], dict[str, np.ndarray]], x0: np.ndarray,
            max_iter: int = 40, max_gauss_newton: int = 8, eps: float = 1e-5,
            pelvis_reach: float | None = None) -> BalanceResult:
    """Minimise Eq. (1) from the rule pose ``x0``: Gauss-Newton steps, then scipy's L-BFGS-B (Section IV).

    ``evaluate(X)`` takes (K, 10) candidates (pelvis offset in units of :data:`PELVIS_SCALE_M`
    metres, then the seven control terms) and returns the residuals of each term
    (:func:`rule_residuals`).  Every evaluation is one batch: the centre and its forward steps in all
    ten coordinates (step ``eps``), which gives Eq. (1), its gradient and the Jacobian ``J`` of the
    residuals at once.

    **Our choice (the paper says BFGS):** Eq. (1) is a sum of squares, so the Jacobian that the gradient
    costs anyway also gives Gauss-Newton's model of it.  The search therefore

    * takes projected Gauss-Newton steps (``-(J^T J)^-1 J^T r``, a control term pushed past 0..1 held on
      its bound) while each lowers Eq. (1), until the model predicts, or a step gains, less than
      :data:`FTOL` of its value (two or three evaluations for a typical threat);
    * then hands the best point to scipy's L-BFGS-B (BFGS with the control terms' 0..1 bounds) on
      coordinates scaled by the Gauss-Newton Hessian's diagonal.  Its projected-gradient tolerance is
      the same criterion (a gradient this small predicts a gain below :data:`FTOL`), so where
      Gauss-Newton has converged BFGS confirms it at once from the cached evaluation; where a kink
      stopped Gauss-Newton (a leg at full stretch, an arm at the end of its reach), BFGS goes on and
      stops when an iteration gains less than :data:`FTOL`.

    Gauss-Newton uses the Jacobian the gradient costs anyway, so it reaches the optimum in fewer
    evaluations of the pose model than L-BFGS-B alone, and BFGS still handles the kinks.

    ``pelvis_reach`` (in :data:`PELVIS_SCALE_M` units): the pelvis's horizontal offset stays within
    this box, a bound both searches keep as they keep the control terms' (the time before the impact
    allows only so much travel; :func:`.anticipation.pelvis_budget_m`).
    """
    x0 = np.asarray(x0, float)
    lo = np.concatenate([np.full(3, -np.inf), np.zeros(len(x0) - 3)])
    hi = np.concatenate([np.full(3, np.inf), np.ones(len(x0) - 3)])
    if pelvis_reach is not None:
        lo[:2], hi[:2] = -pelvis_reach, pelvis_reach
    box = (lo, hi)
    ev = _Evaluations(evaluate, x0, eps)
    start = _gauss_newton(ev, x0, max_gauss_newton, box)
    before = ev.terms_at(x0)
    x, nit, res, stop = _bfgs(ev, start, max_iter, box)
    after = ev.terms_at(x)
    # When the last attempt gained nothing measurable, the kink is the optimum the search can reach.
    kink = int(getattr(res, "status", 0)) == 2 and _gained_nothing(stop, res)
    if stop.stalled:
        message = f"converged: an iteration improved Eq. (1) by less than {FTOL:g} of its value"
    elif kink:
        message = "converged: the line search found no lower value (a kink of Eq. (1))"
    elif int(res.nit) == 0 and res.success:
        message = (f"converged: Gauss-Newton's next step would gain less than {FTOL:g} of Eq. (1), "
                   "and BFGS's projected gradient agrees")
    else:
        message = str(res.message)
    return BalanceResult(x=x, iterations=nit, evaluations=ev.count,
                         success=bool(res.success) or stop.stalled or kink or float(res.fun) < 1e-10,
                         message=message, errors_before=before, errors_after=after)
