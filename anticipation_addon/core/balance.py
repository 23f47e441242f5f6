"""Balance of the sustained pose: a BFGS search over ten degrees of freedom (Section IV).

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
  displacement; control terms outside 0..1 are penalised.
* The gradient is a central difference evaluated for all ten coordinates in one batch (the pose model
  is vectorised, so 21 candidates cost about as much as one), and scipy's BFGS does the rest, started
  from the Gauss-Newton estimate of the Hessian and stopped when an iteration gains less than
  :data:`FTOL` of the objective (besides BFGS's own gradient tolerance).
* The legs are kept in reach (the body is lowered where a leg could not reach its fixed ankle), so
  the feet do not move at all; ``err_footPos`` stays as a guard.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize

from .pose import PoseState

#: Weights of Eq. (1)'s terms (the paper sums them; their units differ, so we weigh them).
WEIGHTS: dict[str, float] = {"bal": 100.0, "handPos": 10.0, "torsoOrient": 1.0, "pelvisHt": 20.0,
                             "footPos": 1000.0}
#: Pelvis offsets are optimised in units of this many metres (keeps the problem well scaled).
PELVIS_SCALE_M: float = 0.1
#: Penalty weight for control terms leaving 0..1.
BOUND_WEIGHT: float = 100.0
#: Weight of a small pull of the control terms toward the rules' values.  Recoil and swivel barely
#: move the wrists or the torso, so without it they would be free directions of Eq. (1) and BFGS would
#: wander along them; with it the search is well posed and converges in a few iterations.
CONTROL_WEIGHT: float = 0.05
#: The search stops when one BFGS iteration lowers Eq. (1) by less than this fraction of its value.
FTOL: float = 3e-3


@dataclass
class Targets:
    """What the balance search holds on to: the rule pose and the desired COM (world units)."""

    com_des: np.ndarray            # (3,)
    wrists: dict[str, np.ndarray]  # side -> (3,) rule-pose wrist positions
    torso: np.ndarray              # (T, 3, 3) rule-pose world rotation deltas of the torso bones
    pelvis_z: float
    feet: np.ndarray               # (M, 3) origination foot points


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


def residuals(state: PoseState, com: np.ndarray, targets: Targets, wrist_idx: dict[str, int],
              torso_slots: np.ndarray, pelvis_idx: int, feet_idx: np.ndarray,
              metres_per_unit: float) -> dict[str, np.ndarray]:
    """The residual vectors (K, R_i) of Eq. (1)'s five terms, in metres and (about) radians.

    Each term of Eq. (1) is the sum of squares of its residuals: the COM's horizontal offset, the wrist
    offsets, twice the vector part of each torso bone's rotation relative to the rule pose (its squared
    norm is ``3 - trace``, about the squared angle), the pelvis height change and the foot point offsets.
    """
    mpu = metres_per_unit
    pts = state.points
    k = len(pts)
    bal = (com[:, :2] - targets.com_des[None, :2]) * mpu
    hand = [(pts[:, i] - targets.wrists[side][None]) * mpu for side, i in wrist_idx.items()]
    rel = np.einsum("tji,ktjl->ktil", targets.torso, state.deltas[:, torso_slots])
    w = 0.5 * np.sqrt(np.maximum(1.0 + np.trace(rel, axis1=2, axis2=3), 1e-12))
    vec = np.stack([rel[..., 2, 1] - rel[..., 1, 2], rel[..., 0, 2] - rel[..., 2, 0],
                    rel[..., 1, 0] - rel[..., 0, 1]], axis=-1) / (2.0 * w[..., None])
    pel = ((pts[:, pelvis_idx, 2] - targets.pelvis_z) * mpu)[:, None]
    foot = ((pts[:, feet_idx] - targets.feet[None]) * mpu).reshape(k, -1)
    return {"bal": bal, "handPos": np.concatenate(hand, axis=1) if hand else np.zeros((k, 0)),
            "torsoOrient": vec.reshape(k, -1), "pelvisHt": pel, "footPos": foot}


def _stack(res: dict[str, np.ndarray], controls: np.ndarray, controls0: np.ndarray) -> np.ndarray:
    """All weighted residuals (K, R): Eq. (1)'s terms, the bound penalty and the pull to the rules."""
    parts = [np.sqrt(WEIGHTS[key]) * r for key, r in res.items()]
    over = np.maximum(controls - 1.0, 0.0) + np.maximum(-controls, 0.0)
    parts.append(np.sqrt(BOUND_WEIGHT) * over)
    parts.append(np.sqrt(CONTROL_WEIGHT) * (controls - controls0[None]))
    return np.concatenate(parts, axis=1)


def _terms(res: dict[str, np.ndarray]) -> dict[str, float]:
    return {key: float(np.sum(r[0] ** 2)) for key, r in res.items()}


def balance(evaluate: Callable[[np.ndarray], dict[str, np.ndarray]], x0: np.ndarray,
            max_iter: int = 40, gtol: float = 1e-5, eps: float = 1e-5) -> BalanceResult:
    """Minimise Eq. (1) with scipy's BFGS from the rule pose ``x0`` (Section IV).

    ``evaluate(X)`` takes (K, 10) candidates (pelvis offset in units of :data:`PELVIS_SCALE_M`
    metres, then the seven control terms) and returns the residuals of each term (:func:`residuals`).
    The gradient is a central difference of all ten coordinates in one batch.  BFGS starts from the
    Gauss-Newton estimate ``2 J^T J`` of the Hessian at the rule pose (the objective is a sum of
    squares, and the same batch gives ``J``), which is what lets it converge in a few iterations.
    """
    x0 = np.asarray(x0, float)
    n = len(x0)
    steps = np.eye(n) * eps
    count = {"evals": 0}
    c0 = x0[3:]

    seen: dict[bytes, dict[str, np.ndarray]] = {}  # the terms at each centre evaluated, to reuse

    def batch(x: np.ndarray) -> np.ndarray:
        xs = np.vstack([x[None], x[None] + steps, x[None] - steps])
        count["evals"] += 1
        terms = evaluate(xs)
        seen[np.asarray(x, float).tobytes()] = {k: v[:1] for k, v in terms.items()}
        return _stack(terms, xs[:, 3:], c0)

    def terms_at(x: np.ndarray) -> dict[str, float]:
        hit = seen.get(np.asarray(x, float).tobytes())
        return _terms(hit if hit is not None else evaluate(np.asarray(x, float)[None]))

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        r = batch(x)
        tot = np.sum(r * r, axis=1)
        return float(tot[0]), (tot[1:n + 1] - tot[n + 1:]) / (2.0 * eps)

    r0 = batch(x0)
    jac = ((r0[1:n + 1] - r0[n + 1:]) / (2.0 * eps)).T     # (R, n)
    evals, evecs = np.linalg.eigh(2.0 * jac.T @ jac)
    evals = np.maximum(evals, 1e-6 * max(float(evals.max()), 1e-12))
    hess_inv = (evecs / evals) @ evecs.T
    before = terms_at(x0)
    last = {"f": float(np.sum(r0[0] ** 2)), "stalled": False}

    def stop_when_flat(intermediate_result) -> None:
        # BFGS has no tolerance on the objective; stop once an iteration gains less than FTOL of it.
        f = float(intermediate_result.fun)
        if last["f"] - f <= FTOL * max(f, 1e-12):
            last["stalled"] = True
            raise StopIteration
        last["f"] = f

    res = minimize(fun, x0, jac=True, method="BFGS", callback=stop_when_flat,
                   options={"maxiter": max_iter, "gtol": gtol, "hess_inv0": 0.5 * (hess_inv + hess_inv.T)})
    after = terms_at(res.x)
    # BFGS's "precision loss" (status 2): the line search found no lower Eq. (1) along the search
    # direction.  The objective has kinks (legs at full stretch, arms at the end of their reach) where
    # the optimum often sits, so the gradient need not vanish there; when that last attempt gained
    # nothing measurable this is the optimum the search can reach.
    precision = (int(getattr(res, "status", 0)) == 2
                 and last["f"] - float(res.fun) <= FTOL * max(abs(float(res.fun)), 1e-12))
    if last["stalled"]:
        message = f"converged: an iteration improved Eq. (1) by less than {FTOL:g} of its value"
    elif precision:
        message = "converged: the line search found no lower value (a kink of Eq. (1))"
    else:
        message = str(res.message)
    return BalanceResult(x=res.x, iterations=int(res.nit), evaluations=count["evals"],
                         success=bool(res.success) or last["stalled"] or precision or res.fun < 1e-10,
                         message=message, errors_before=before, errors_after=after)
