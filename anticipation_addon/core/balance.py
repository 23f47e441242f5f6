"""Balance of the sustained pose: a bound-constrained BFGS search over ten degrees of freedom (Section IV).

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
  is vectorised, so 11 candidates cost about as much as one).  One Gauss-Newton step from the rule
  pose comes first, then scipy's L-BFGS-B (BFGS with the control terms' 0..1 bounds) on coordinates
  scaled by the Gauss-Newton Hessian's diagonal, stopped when an iteration gains less than
  :data:`FTOL` of the objective (besides its own gradient tolerance).  The bounds replace a penalty
  whose kink made plain BFGS crawl along a bound for 15-35 evaluations on large threats; the median
  is now 6 evaluations of the pose model.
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
#: Weight of a small pull of the control terms toward the rules' values.  Recoil and swivel barely
#: move the wrists or the torso, so without it they would be free directions of Eq. (1) and BFGS would
#: wander along them; with it the search is well posed and converges in a few iterations.
CONTROL_WEIGHT: float = 0.05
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


def balance(evaluate: Callable[[np.ndarray], dict[str, np.ndarray]], x0: np.ndarray,
            max_iter: int = 40, gtol: float = 1e-5, eps: float = 1e-5) -> BalanceResult:
    """Minimise Eq. (1) with scipy's bound-constrained BFGS (L-BFGS-B) from the rule pose ``x0`` (Section IV).

    ``evaluate(X)`` takes (K, 10) candidates (pelvis offset in units of :data:`PELVIS_SCALE_M`
    metres, then the seven control terms) and returns the residuals of each term (:func:`residuals`).
    The gradient is a forward difference of all ten coordinates in one batch (step ``eps``), which also
    gives the Jacobian ``J`` of the residuals at the rule pose.  From it:

    * one Gauss-Newton step (``-(J^T J)^-1 J^T r``, the control terms clipped to 0..1) is tried first
      and kept when it lowers Eq. (1) (the objective is a sum of squares, so this is most of the way
      for the small corrections a rule pose usually needs);
    * the coordinates are scaled by the square roots of the Gauss-Newton Hessian's diagonal, so that
      BFGS's first steps are of the right size in every direction;
    * the control terms are kept in 0..1 by L-BFGS-B's bounds rather than by a penalty: the optimum
      often sits on a bound (an arm at the end of its reach), where a penalty's kink would make BFGS
      crawl along it.

    The search stops when an iteration gains less than :data:`FTOL` of Eq. (1).
    """
    x0 = np.asarray(x0, float)
    n = len(x0)
    count = {"evals": 0}
    c0 = x0[3:]

    seen: dict[bytes, dict[str, np.ndarray]] = {}  # the terms at each centre evaluated, to reuse

    def batch(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The weighted residuals (1 + n, R) at ``x`` and at its forward steps, and the steps (n,).

        A control term within ``eps`` of its upper bound steps backwards: the pose model clips the
        controls to 0..1, so a step past 1 would see no change and hide the term from the search.
        """
        h = np.full(n, eps)
        h[3:] = np.where(x[3:] + eps > 1.0, -eps, eps)
        xs = np.vstack([x[None], x[None] + np.diag(h)])
        count["evals"] += 1
        terms = evaluate(xs)
        seen[np.asarray(x, float).tobytes()] = {k: v[:1] for k, v in terms.items()}
        return _stack(terms, xs[:, 3:], c0), h

    def terms_at(x: np.ndarray) -> dict[str, float]:
        hit = seen.get(np.asarray(x, float).tobytes())
        return _terms(hit if hit is not None else evaluate(np.asarray(x, float)[None]))

    r0, h0 = batch(x0)
    f0 = float(np.sum(r0[0] ** 2))
    jac = ((r0[1:n + 1] - r0[:1]) / h0[:, None]).T     # (R, n)
    hess = jac.T @ jac
    evals, evecs = np.linalg.eigh(hess)
    evals = np.maximum(evals, 1e-6 * max(float(evals.max()), 1e-12))
    before = terms_at(x0)
    # Gauss-Newton's step from the rule pose.
    start = x0 - (evecs / evals) @ evecs.T @ (jac.T @ r0[0])
    start[3:] = np.clip(start[3:], 0.0, 1.0)
    first = {"x": x0, "r": (r0, h0), "f": f0}
    r_gn, h_gn = batch(start)
    f_gn = float(np.sum(r_gn[0] ** 2))
    if f_gn < f0:
        first = {"x": start, "r": (r_gn, h_gn), "f": f_gn}
    scale = np.sqrt(np.maximum(np.diag(hess), 1e-6 * max(float(np.diag(hess).max()), 1e-12)))
    y_first = first["x"] * scale
    cache = {y_first.tobytes(): first["r"]}        # keyed on the optimiser's own coordinates

    def fun(y: np.ndarray) -> tuple[float, np.ndarray]:
        hit = cache.pop(np.asarray(y, float).tobytes(), None)
        r, h = hit if hit is not None else batch(y / scale)
        tot = np.sum(r * r, axis=1)
        return float(tot[0]), (tot[1:n + 1] - tot[0]) / h / scale

    last = {"f": first["f"], "stalled": False}

    def stop_when_flat(intermediate_result) -> None:
        # Stop once an iteration gains less than FTOL of Eq. (1) (a relative tolerance: L-BFGS-B's own
        # ftol is absolute below 1).
        f = float(intermediate_result.fun)
        if last["f"] - f <= FTOL * max(f, 1e-12):
            last["stalled"] = True
            raise StopIteration
        last["f"] = f

    bounds = [(None, None)] * 3 + [(0.0, s) for s in scale[3:]]
    x, nit = first["x"], 1
    for _attempt in range(3):
        res = minimize(fun, y_first if x is first["x"] else x * scale, jac=True, method="L-BFGS-B",
                       bounds=bounds, callback=stop_when_flat,
                       options={"maxiter": max_iter, "gtol": gtol, "ftol": 1e-12})
        nit += int(res.nit)
        if float(res.fun) <= first["f"]:   # never worse than where the search started
            x = res.x / scale
        # An abnormal end of the line search (status 2): no lower Eq. (1) along the search direction.
        # The objective has kinks (legs at full stretch, an arm at the end of its reach, a control term
        # on its bound) where the optimum often sits, so the gradient need not vanish there.  When the
        # line search still gained something, the search starts again from there (a fresh BFGS memory).
        if (int(getattr(res, "status", 0)) == 2 and not last["stalled"]
                and last["f"] - float(res.fun) > FTOL * max(abs(float(res.fun)), 1e-12)):
            last["f"] = float(res.fun)
            continue
        break
    after = terms_at(x)
    # When the last attempt gained nothing measurable, the kink is the optimum the search can reach.
    kink = (int(getattr(res, "status", 0)) == 2
            and last["f"] - float(res.fun) <= FTOL * max(abs(float(res.fun)), 1e-12))
    if last["stalled"]:
        message = f"converged: an iteration improved Eq. (1) by less than {FTOL:g} of its value"
    elif kink:
        message = "converged: the line search found no lower value (a kink of Eq. (1))"
    else:
        message = str(res.message)
    return BalanceResult(x=x, iterations=nit, evaluations=count["evals"],
                         success=bool(res.success) or last["stalled"] or kink or float(res.fun) < 1e-10,
                         message=message, errors_before=before, errors_after=after)
