"""The transition into a reaction clip after the physics (Section V-C; Zordan et al. 2005, the paper's [34]).

After a violent hit the simulated body does not go back to its capture: it goes on into the frame of a
*reaction library* (clips the user marked as reactions: a stagger, a fall) that best matches its state
at the release, aligned in position and facing, and blended into.

* :func:`features`: per frame, what is matched, root-relative and facing-invariant (each term weighted,
  so that the cost is a plain squared distance):

  - pose: each mapped bone's rotation relative to its parent (the root's relative to the character's
    heading frame: facing, left, up), as the nine entries of its rotation matrix, weight
    :data:`POSE_WEIGHT`; the root's height (metres), :data:`HEIGHT_WEIGHT`;
  - joint velocities (the backward difference to the frame before): each bone's angular velocity in
    its parent's frame (the root's in its own), rad/s, :data:`ANGULAR_VELOCITY_WEIGHT`, and the root's
    linear velocity in the heading frame, m/s, :data:`LINEAR_VELOCITY_WEIGHT`.

* :func:`best_match`: the frame of least cost over every frame of every clip at once (one vectorised
  squared distance; ties go to the first clip, then the first frame).
* :func:`alignment`: the world transform (a turn about the vertical through the clip's root, then a
  horizontal move) that puts the clip's root and facing at the matched frame on the simulated body's at
  the release; heights are the clip's own.
* :func:`blend_into`: the result after the release: the simulated pose's offset from the aligned clip
  decays as in the return to the capture (:func:`.impact_blend.return_offsets`, velocity-continuous at
  the release for the root's translation, monotone for the rotations), the clip then plays on from the
  matched frame; past the clip's last frame its last pose is held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .frame import UP
from .impact_blend import return_frames, return_offsets, rotation_offsets

#: Weights of the matched terms (the cost is the sum of weight x squared difference).  A rotation
#: matrix's entries differ by about 2 x angle^2 in total (0.02 for 6 degrees of one bone).
POSE_WEIGHT: float = 1.0
HEIGHT_WEIGHT: float = 100.0              # per m^2: 1 cm of root height costs 0.01
ANGULAR_VELOCITY_WEIGHT: float = 0.01     # per (rad/s)^2: 1 rad/s costs as much as about 4 degrees
LINEAR_VELOCITY_WEIGHT: float = 0.1       # per (m/s)^2
#: The shortest blend into the reaction (seconds); :func:`.impact_blend.return_frames` lengthens it
#: so that the decaying offset keeps within its share of the bone-speed bound.
BLEND_MIN_S: float = 0.1


@dataclass(frozen=True)
class FeatureSpec:
    """What :func:`features` reads from world matrices (F, B, 4, 4).

    Attributes:
        bones: indices of the mapped bones (the root included or not: it is always matched).
        parents: (B,) every bone's parent index (-1 for a root).
        root: the index of the root bone (the pelvis).
        metres_per_unit: the rig's scale; fps: frames per second of the matrices.
    """

    bones: tuple[int, ...]
    parents: tuple[int, ...]
    root: int
    metres_per_unit: float
    fps: float


def heading(facing: np.ndarray) -> np.ndarray:
    """(F, 3, 3) the heading frames (columns facing, left, up) of horizontal unit facings (F, 3)."""
    f = np.asarray(facing, float)
    f = f / np.linalg.norm(f, axis=-1, keepdims=True)
    return np.stack([f, np.cross(UP, f), np.broadcast_to(UP, f.shape)], axis=-1)


def _rotations(world: np.ndarray) -> np.ndarray:
    """(F, B, 3, 3) the world matrices' rotations (their columns normalised: a scaled rig)."""
    r = np.asarray(world, float)[..., :3, :3]
    return r / np.linalg.norm(r, axis=-2, keepdims=True)


def _rotvec(m: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors of rotation matrices (..., 3, 3)."""
    flat = m.reshape(-1, 3, 3)
    return Rotation.from_matrix(flat).as_rotvec().reshape(m.shape[:-2] + (3,))


def features(world: np.ndarray, facing: np.ndarray, spec: FeatureSpec) -> np.ndarray:
    """(F - 1, D) the weighted features of frames 1 .. F-1 of ``world`` (F, B, 4, 4), rig units, with
    the character's facing (F, 3) on each frame (Section V-C's match of pose and joint velocities).

    Frame i's velocities are its backward difference to frame i - 1, so the first frame has none.
    """
    world = np.asarray(world, float)
    if world.ndim != 4 or len(world) < 2:
        raise ValueError("features need world matrices on at least two frames")
    rot = _rotations(world)
    head = heading(facing)
    r = spec.root
    others = [b for b in spec.bones if b != r]
    par = np.array([spec.parents[b] for b in others], int)
    root_rel = np.einsum("fji,fjk->fik", head, rot[:, r])                        # H^T R_root
    local = np.empty((len(world), len(others), 3, 3))
    has = par >= 0
    local[:, has] = np.einsum("fbji,fbjk->fbik", rot[:, par[has]], rot[:, np.array(others, int)[has]])
    if not has.all():   # a second root among the mapped bones: relative to the heading, as the root
        local[:, ~has] = np.einsum("fji,fbjk->fbik", head, rot[:, np.array(others, int)[~has]])
    pose = np.concatenate([root_rel.reshape(len(world), 9), local.reshape(len(world), -1)], axis=1)
    height = world[:, r, 2, 3] * spec.metres_per_unit
    fps = spec.fps
    w_root = _rotvec(np.einsum("fji,fjk->fik", rot[:-1, r], rot[1:, r])) * fps
    w_local = _rotvec(np.einsum("fbji,fbjk->fbik", local[:-1], local[1:])) * fps
    step = (world[1:, r, :3, 3] - world[:-1, r, :3, 3]) * spec.metres_per_unit * fps
    v_root = np.einsum("fji,fj->fi", head[1:], step)
    return np.concatenate([
        math.sqrt(POSE_WEIGHT) * pose[1:],
        math.sqrt(HEIGHT_WEIGHT) * height[1:, None],
        math.sqrt(ANGULAR_VELOCITY_WEIGHT) * w_root,
        math.sqrt(ANGULAR_VELOCITY_WEIGHT) * w_local.reshape(len(world) - 1, -1),
        math.sqrt(LINEAR_VELOCITY_WEIGHT) * v_root,
    ], axis=1)


@dataclass(frozen=True)
class Match:
    """The best-matching frame: ``clip`` (index into the library's clips), ``frame`` (index into that
    clip's frames, at least 1) and its ``cost``."""

    clip: int
    frame: int
    cost: float


def costs(query: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """(N,) the cost of each candidate's features (N, D) against the query's (D,)."""
    d = np.asarray(candidates, float) - np.asarray(query, float)[None]
    return np.einsum("nd,nd->n", d, d)


def best_match(query: np.ndarray, library: list[np.ndarray]) -> Match:
    """The least-cost frame over every clip's features (each (F_k - 1, D), :func:`features`), all frames
    of all clips compared at once."""
    if not library or not any(len(f) for f in library):
        raise ValueError("the reaction library has no frame to match")
    stacked = np.concatenate([f for f in library if len(f)], axis=0)
    owner = np.concatenate([np.full(len(f), k) for k, f in enumerate(library) if len(f)])
    start = np.concatenate([np.arange(len(f)) for f in library if len(f)])
    c = costs(query, stacked)
    i = int(np.argmin(c))
    return Match(clip=int(owner[i]), frame=int(start[i]) + 1, cost=float(c[i]))


def yaw(facing: np.ndarray) -> float:
    """The facing's angle about the vertical (radians, from world X)."""
    return math.atan2(float(facing[1]), float(facing[0]))


def alignment(root_from: np.ndarray, facing_from: np.ndarray, root_to: np.ndarray,
              facing_to: np.ndarray) -> np.ndarray:
    """(4, 4) the world transform that turns ``facing_from`` into ``facing_to`` about the vertical through
    ``root_from`` and moves ``root_from``'s horizontal position onto ``root_to``'s (its height kept)."""
    a = yaw(facing_to) - yaw(facing_from)
    c, s = math.cos(a), math.sin(a)
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    p_from = np.asarray(root_from, float)
    t[:2, 3] = np.asarray(root_to, float)[:2] - t[:2, :2] @ p_from[:2]
    return t


@dataclass
class Blend:
    """What :func:`blend_into` makes: the channels on the frames after the release and the blend's
    length in frames (the first frame on the reaction is the release + ``length`` + 1)."""

    rotation: np.ndarray
    location: np.ndarray
    scale: np.ndarray
    length: int


def blend_into(sim_rot: np.ndarray, sim_loc: np.ndarray, clip_rot: np.ndarray, clip_loc: np.ndarray,
               clip_scale: np.ndarray, frame: int, n_after: int, fps: float) -> Blend:
    """The ``n_after`` frames after the release: a blend from the simulated pose into the aligned clip,
    then the clip from its frame ``frame`` + 1 + blend on, its last pose held past its end.

    Args:
        sim_rot, sim_loc: (2, B, 4) and (2, B, 3) the simulated channels on the frame before the
            release and on the release.
        clip_rot, clip_loc, clip_scale: (T, B, ...) the aligned clip's channels on its frames.
        frame: the matched frame (index into the clip, at least 1): the release's counterpart.
        n_after: frames of the result after the release; fps: its frame rate.
    """
    if n_after < 1:
        raise ValueError("no frame after the release to blend into the reaction")
    idx = np.clip(frame - 1 + np.arange(n_after + 2), 0, len(clip_rot) - 1)   # release - 1 .. the end
    t_rot, t_loc, t_scale = clip_rot[idx], clip_loc[idx], clip_scale[idx]
    angle = float(np.linalg.norm(rotation_offsets(sim_rot[1], t_rot[1]), axis=-1).max())
    length = min(return_frames(angle, fps, int(math.ceil(BLEND_MIN_S * fps))), n_after)
    rot, loc = return_offsets(sim_rot[1], sim_rot[0], t_rot[:length + 2], sim_loc[1], sim_loc[0],
                              t_loc[:length + 2], length)
    out_rot = t_rot[2:].copy()
    out_loc = t_loc[2:].copy()
    out_rot[:length], out_loc[:length] = rot, loc
    return Blend(rotation=out_rot, location=out_loc, scale=t_scale[2:].copy(), length=int(length))
