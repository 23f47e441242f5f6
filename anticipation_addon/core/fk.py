"""Forward and inverse kinematics of the skeleton, vectorised over frames (Section III-B).

The paper's character (Section III-B, Fig. 3) is a hierarchy of rigid segments whose world transforms
follow from the joint rotations.  Here the hierarchy is the armature's own, and the maths is Blender's
(``BKE_pose_where_is_bone``, ``BKE_bone_parent_transform_calc_from_matrices``) so results match
``PoseBone.matrix`` after ``scene.frame_set``:

* ``matrix_basis = T(location) R S``; a *connected* bone ignores its location, as Blender does.
* A bone's armature-space matrix is its parent transform applied to its basis: with full inheritance
  ``parent_pose @ offset @ basis`` (``offset`` = the bone's rest matrix relative to its parent's).
  Hinge bones (``use_inherit_rotation = False``), every ``inherit_scale`` mode ('FULL', 'FIX_SHEAR',
  'ALIGNED', 'AVERAGE', 'NONE', 'NONE_LEGACY') and ``use_local_location = False`` follow Blender's
  formulas.  Constraints, drivers and B-Bone properties are not evaluated.

All functions work on ``F`` frames at once.  Every bone's ``offset @ basis`` for every frame comes from
one small matrix product per bone (the quaternion-to-matrix map is quadratic, so it is linear in the
products of the quaternion's components); the only Python loops are over blocks of frames (a long
clip is chained :data:`_BLOCK` frames at a time, in small reused work arrays) and the depth levels of
the hierarchy (a level's bones are batched), plus one step per bone that needs Blender's special
inheritance rules.  An ``inherit_scale`` mode this module does not know raises NotImplementedError
naming the bone.  Per-skeleton constants are cached, by the skeleton's contents (a skeleton read
again from the same armature shares them): a :class:`Skeleton` is rest data, not edited in place.
Matrices are float64 ``(F, B, 4, 4)``, the 3x3 part's columns being the bone's X, Y, Z axes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .caches import BoundedCache
from .rotations import cm_quaternions, quaternions_to_matrices
from .skeleton import PoseChannels, Skeleton, contents_key
from .vec import (
    ADJUGATE_TERMS,
    affine_inverse,
    cm_apply,
    cm_inverse,
    cm_mul,
    column_norms,
    det3,
    inverse3,
    unit_columns,
)

#: ``Bone.inherit_scale`` modes implemented (all of Blender's).
INHERIT_SCALE_MODES: tuple[str, ...] = ("FULL", "FIX_SHEAR", "ALIGNED", "AVERAGE", "NONE", "NONE_LEGACY")


# ----------------------------------------------------------------------------------------------------
# Small vectorised matrix helpers (Blender's math_matrix.cc, on the 3x3 part, columns = axes).


def _scale_columns(m: np.ndarray, s: np.ndarray) -> np.ndarray:
    """A copy of ``m`` with its first three columns' 3D parts scaled by ``s`` (``rescale_m4``)."""
    out = m.copy()
    out[..., :3, :3] *= s[..., None, :]
    return out


def _normalise_columns(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(``normalize_m4_ex``) the 4x4 matrix with unit axis columns, and the columns' former lengths."""
    out = m.copy()
    out[..., :3, :3], n = unit_columns(m[..., :3, :3])
    return out, n


def _orthogonalize_stable_y(m: np.ndarray, normalize: bool) -> np.ndarray:
    """Blender's ``orthogonalize_m4_stable(m, 1, normalize)``: keep Y, make X and Z orthogonal to it.

    Vectorised over leading dimensions.  With ``normalize`` the axes come out unit length; without,
    the shear is removed preserving area and proportion, as Blender does.
    """
    out = m.copy()
    v1 = out[..., :3, 1]
    v2 = out[..., :3, 0]
    v3 = out[..., :3, 2]
    len_sq_v1 = np.sum(v1 * v1, axis=-1, keepdims=True)
    pos = len_sq_v1 > 0.0
    safe = np.where(pos, len_sq_v1, 1.0)
    v2 = np.where(pos, v2 - v1 * np.sum(v2 * v1, axis=-1, keepdims=True) / safe, v2)
    v3 = np.where(pos, v3 - v1 * np.sum(v3 * v1, axis=-1, keepdims=True) / safe, v3)
    if normalize:
        v1 = np.where(pos, v1 / np.sqrt(safe), v1)
    len2 = np.linalg.norm(v2, axis=-1, keepdims=True)
    len3 = np.linalg.norm(v3, axis=-1, keepdims=True)
    n2 = v2 / np.where(len2 == 0.0, 1.0, len2)
    n3 = v3 / np.where(len3 == 0.0, 1.0, len3)
    cos = np.sum(n2 * n3, axis=-1, keepdims=True)
    fix = (np.abs(cos) > 1e-4) & (np.abs(cos) < 1.0 - np.finfo(np.float32).eps)
    if np.any(fix):
        angle = np.arccos(np.clip(cos, -1.0, 1.0))
        target = angle + (0.5 * np.pi - angle) / 2.0
        t2 = n2 - n3 * cos
        t2n = np.linalg.norm(t2, axis=-1, keepdims=True)
        t2 = t2 * (np.sin(target) / np.where(t2n == 0.0, 1.0, t2n)) + n3 * np.cos(target)
        t3 = np.cross(np.cross(t2, n3), t2)
        t3 /= np.where(np.linalg.norm(t3, axis=-1, keepdims=True) == 0.0, 1.0,
                       np.linalg.norm(t3, axis=-1, keepdims=True))
        n2 = np.where(fix, t2, n2)
        n3 = np.where(fix, t3, n3)
        if not normalize:
            fac = np.sqrt(np.sin(angle))
            v2 = np.where(fix, n2 * len2 * fac, v2)
            v3 = np.where(fix, n3 * len3 * fac, v3)
    if normalize:
        v2, v3 = n2, n3
    out[..., :3, 0] = v2
    out[..., :3, 1] = v1
    out[..., :3, 2] = v3
    return out


def _size_fix_shear(m: np.ndarray) -> np.ndarray:
    """Blender's ``mat4_to_size_fix_shear``: axis lengths rescaled to the matrix's true volume."""
    size = column_norms(m[..., :3, :3])
    volume = np.prod(size, axis=-1)
    det = det3(m[..., :3, :3])
    fac = np.cbrt(np.abs(det / np.where(volume == 0.0, 1.0, volume)))
    return np.where((volume != 0.0)[..., None], size * fac[..., None], size)


# ----------------------------------------------------------------------------------------------------
# Skeleton constants.


def offset_matrices(skel: Skeleton) -> np.ndarray:
    """(B, 4, 4) each bone's rest matrix relative to its parent's (the root's: its own rest matrix).

    Blender's ``BKE_bone_offset_matrix_get``: ``bone_mat`` with the head offset by the parent's length
    along its Y axis, which equals ``inverse(parent.matrix_local) @ bone.matrix_local``.
    """
    cached = getattr(skel, "_offset_matrices", None)
    if cached is not None:
        return cached
    rest = np.asarray(skel.rest, float)
    parents = np.asarray(skel.parents)
    offs = rest.copy()
    has = parents >= 0
    if np.any(has):
        offs[has] = np.linalg.inv(rest[parents[has]]) @ rest[has]
    skel._offset_matrices = offs  # rest data: never edited in place
    return offs


def depth_levels(skel: Skeleton) -> np.ndarray:
    """(B,) each bone's depth in the hierarchy (roots 0)."""
    depth = np.zeros(len(skel), dtype=int)
    for i, p in enumerate(skel.parents):
        if p >= 0:
            depth[i] = depth[p] + 1
    return depth


def _is_simple(skel: Skeleton) -> np.ndarray:
    """(B,) bones whose pose matrix is ``parent_pose @ offset @ basis`` (Blender's usual case)."""
    parents = np.asarray(skel.parents)
    full = np.array([m == "FULL" for m in skel.inherit_scale], dtype=bool)
    local = np.asarray(skel.local_location, bool)
    inherit = np.asarray(skel.inherit_rotation, bool)
    return local & ((parents < 0) | (inherit & full))


def _check_modes(skel: Skeleton) -> None:
    for name, mode in zip(skel.names, skel.inherit_scale, strict=True):
        if mode not in INHERIT_SCALE_MODES:
            raise NotImplementedError(f"bone {name!r}: inherit_scale mode {mode!r} is not implemented")


# ----------------------------------------------------------------------------------------------------
# Forward kinematics.


def _check_pose(skel: Skeleton, pose: PoseChannels) -> None:
    b = len(skel)
    for attr, width in (("location", 3), ("rotation", 4), ("scale", 3)):
        shape = getattr(pose, attr).shape
        if len(shape) != 3 or shape[1:] != (b, width):
            raise ValueError(f"pose {attr} has shape {shape}, expected (frames, {b}, {width})")


def _assemble(rot: np.ndarray, loc: np.ndarray) -> np.ndarray:
    out = np.zeros(rot.shape[:-2] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = loc
    out[..., 3, 3] = 1.0
    return out


def _basis_location(skel: Skeleton, pose: PoseChannels) -> np.ndarray:
    """(F, B, 3) locations as Blender uses them: zero for connected bones."""
    return np.where(np.asarray(skel.connected, bool)[None, :, None], 0.0, pose.location)


def basis_matrices(skel: Skeleton, pose: PoseChannels) -> np.ndarray:
    """(F, B, 4, 4) each bone's local transform ``T(location) R S`` (Blender's ``matrix_basis``).

    Connected bones have no translation, as in Blender, whose ``BKE_pchan_to_mat4`` drops the location
    of a connected bone.  Section III-B.
    """
    _check_pose(skel, pose)
    rot = quaternions_to_matrices(pose.rotation) * np.asarray(pose.scale, float)[..., None, :]
    return _assemble(rot, _basis_location(skel, pose))


def _parent_transform(skel: Skeleton, i: int, parent_pose: np.ndarray | None, offs: np.ndarray):
    """Blender's ``BoneParentTransform`` of bone ``i`` on every frame: (rotscale, loc_mat, post_scale).

    ``parent_pose`` is (F, 4, 4) or None for a root.  Shapes (F, 4, 4), (F, 4, 4), (F, 3).
    """
    local = bool(skel.local_location[i])
    if parent_pose is None:
        n = 1
        rotscale = offs[None]
        if local:
            loc_mat = rotscale
        else:
            loc_mat = np.eye(4)[None].copy()
            loc_mat[:, :3, 3] = offs[:3, 3]
        return rotscale, loc_mat, np.ones((n, 3))
    mode = skel.inherit_scale[i]
    if mode not in INHERIT_SCALE_MODES:
        raise NotImplementedError(f"bone {skel.names[i]!r}: inherit_scale mode {mode!r} is not implemented")
    f = parent_pose.shape[0]
    post_scale = np.ones((f, 3))
    use_rotation = bool(skel.inherit_rotation[i])
    full = use_rotation and mode == "FULL"
    if full:
        rotscale = parent_pose @ offs
    else:
        if use_rotation:
            tmat = parent_pose
            if mode in ("NONE", "AVERAGE"):
                tmat = _orthogonalize_stable_y(tmat, True)
            elif mode == "ALIGNED":
                tmat, post_scale = _normalise_columns(_orthogonalize_stable_y(tmat, False))
            elif mode == "NONE_LEGACY":
                tmat, _ = _normalise_columns(tmat)
        else:
            p = int(skel.parents[i])
            tmat = np.broadcast_to(np.asarray(skel.rest[p], float), (f, 4, 4))
            if mode == "FULL":
                tmat = _scale_columns(tmat, column_norms(parent_pose[..., :3, :3]))
            elif mode == "FIX_SHEAR":
                tmat = _scale_columns(tmat, _size_fix_shear(parent_pose))
            elif mode == "ALIGNED":
                post_scale = _size_fix_shear(parent_pose)
        if mode == "AVERAGE":
            vol = np.cbrt(np.abs(det3(parent_pose[:, :3, :3])))
            tmat = tmat.copy()
            tmat[:, :3, :3] *= vol[:, None, None]
        rotscale = tmat @ offs
        if mode == "FIX_SHEAR":
            rotscale = _orthogonalize_stable_y(rotscale, False)
    if not local:
        loc_mat = np.zeros((f, 4, 4))
        loc_mat[:, :3, :3] = parent_pose[:, :3, :3]
        loc_mat[:, :3, 3] = (parent_pose @ offs[:, 3])[:, :3]
        loc_mat[:, 3, 3] = 1.0
    elif not full:
        loc_mat = parent_pose @ offs
    else:
        loc_mat = rotscale
    return rotscale, loc_mat, post_scale


def _apply_parent(rotscale, loc_mat, post_scale, basis: np.ndarray) -> np.ndarray:
    """``BKE_bone_parent_transform_apply`` on (F, 4, 4) basis matrices."""
    out = rotscale @ basis
    out[..., :3, 3] = (loc_mat[..., :3, :3] @ basis[..., :3, 3, None])[..., 0] + loc_mat[..., :3, 3]
    out[..., :3, :3] *= post_scale[..., None, :]
    return out


# Quaternion (w, x, y, z) -> rotation matrix is a quadratic form in the 10 products q_k q_l (k <= l) of
# a unit q.  ``offset @ T(loc) R(q)`` is then linear in the features [q_k q_l, loc, 1]: one small matrix
# product per bone (a BLAS call) gives every frame's 4x4 local matrix at once.
_PAIRS: tuple[tuple[int, int], ...] = tuple((k, l) for k in range(4) for l in range(k, 4))


def _quadratic_form() -> np.ndarray:
    """(10, 3, 3): R(q)[i, j] = sum_m Q[m, i, j] * q_k q_l with (k, l) = _PAIRS[m], for unit q."""
    quad = np.zeros((4, 4, 3, 3))
    w, x, y, z = range(4)
    quad[w, w] = np.eye(3)
    quad[x, x] = np.diag([1.0, -1.0, -1.0])
    quad[y, y] = np.diag([-1.0, 1.0, -1.0])
    quad[z, z] = np.diag([-1.0, -1.0, 1.0])
    for (a, b), (i, j), sign in (((x, y), (0, 1), 1), ((w, z), (0, 1), -1), ((x, y), (1, 0), 1),
                                 ((w, z), (1, 0), 1), ((x, z), (0, 2), 1), ((w, y), (0, 2), 1),
                                 ((x, z), (2, 0), 1), ((w, y), (2, 0), -1), ((y, z), (1, 2), 1),
                                 ((w, x), (1, 2), -1), ((y, z), (2, 1), 1), ((w, x), (2, 1), 1)):
        quad[a, b, i, j] += 2.0 * sign
    return np.array([quad[k, l] for k, l in _PAIRS])


_QUAD = _quadratic_form()


class _Plan:
    """Per-skeleton constants of forward kinematics.

    Bones are reordered breadth first (``order``: by depth level; within a level the usual-case bones
    first, in the order of their parents), so each level's batch is a contiguous slice of the
    bone-major work arrays, and so, often, are its parents (no gather needed).
    """

    def __init__(self, skel: Skeleton) -> None:
        _check_modes(skel)
        self.parents = np.asarray(skel.parents)
        self.offs = offset_matrices(skel)
        self.simple = _is_simple(skel)
        self.all_simple = bool(np.all(self.simple))
        n = len(skel)
        depth = depth_levels(skel)
        slot = np.full(n, -1)
        order: list[int] = []
        self.levels: list[tuple[int, int, slice | np.ndarray, np.ndarray]] = []
        for level in range(int(depth.max()) + 1):
            at = np.flatnonzero(depth == level)
            parent_slot = np.where(self.parents[at] >= 0, slot[self.parents[at]], -1)
            at = at[np.lexsort((parent_slot, ~self.simple[at]))]
            start = len(order)
            stop = start + int(np.count_nonzero(self.simple[at]))
            slot[at] = np.arange(start, start + len(at))
            order.extend(int(i) for i in at)
            ps = slot[self.parents[at[: stop - start]]]
            if level == 0 or stop == start:
                parents: slice | np.ndarray = slice(0, 0)
            elif np.all(ps == ps[0]):
                parents = slice(int(ps[0]), int(ps[0]) + 1)  # one parent: broadcast
            elif np.all(np.diff(ps) == 1):
                parents = slice(int(ps[0]), int(ps[-1]) + 1)
            else:
                parents = ps
            self.levels.append((start, stop, parents, at[stop - start:]))
        self.order = np.array(order)
        self.slot = slot  # bone index -> position in the breadth-first order
        self.connected = np.asarray(skel.connected, bool)[self.order]
        # (B, 14, 16), level order: features [q_k q_l (10), loc (3), 1] -> the 16 entries of
        # offset @ T(loc) R(q).
        offs = self.offs[self.order]
        lin = np.zeros((n, 14, 4, 4))
        lin[:, :10, :3, :3] = np.einsum("bij,mjk->bmik", offs[:, :3, :3], _QUAD)
        lin[:, 10:13, :3, 3] = offs[:, :3, :3].transpose(0, 2, 1)
        lin[:, 13, :3, 3] = offs[:, :3, 3]
        lin[:, 13, 3, 3] = 1.0
        self.linear = lin.reshape(n, 14, 16)


#: Frames per block of forward kinematics: a long clip is chained a block at a time, so the work
#: arrays stay small (in cache, and reused instead of freshly mapped memory for every clip).
_BLOCK = 128
#: The work arrays of the last few block shapes (bones, frames), see :func:`_scratch`.
_SCRATCH: BoundedCache[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = BoundedCache(3)


def _scratch(n_bones: int, n_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Work arrays for a block of ``n_frames`` of ``n_bones``, reused between blocks and calls: rotations
    (4, B, F), features (14, B, F), and matrices (B, F, 4, 4), each of exactly that size (a view of a
    larger array would change BLAS's rounding)."""
    key = (n_bones, n_frames)
    hit = _SCRATCH.get(key)
    if hit is None:
        hit = (np.empty((4, n_bones, n_frames)), np.empty((14, n_bones, n_frames)),
               np.empty((n_bones, n_frames, 4, 4)))
    return _SCRATCH.put(key, hit)   # the most recently used last


#: Plans by skeleton contents (:func:`.skeleton.contents_key`): a skeleton read again from the same
#: armature (every analysis reads its own) is another object with the same plan.
_PLANS_BY_CONTENTS: BoundedCache[tuple, _Plan] = BoundedCache(4)


def _plan(skel: Skeleton) -> _Plan:
    """The :class:`_Plan` of ``skel``, kept in ``skel.derived`` with the rest matrices it was made for
    (skeletons are rest data: not edited in place)."""
    hit = skel.derived.fk_plan
    if hit is not None and hit[0] is skel.rest:
        return hit[1]
    contents = contents_key(skel)
    plan = _PLANS_BY_CONTENTS.get(contents)
    if plan is None:
        plan = _PLANS_BY_CONTENTS.put(contents, _Plan(skel))
    skel.derived.fk_plan = (skel.rest, plan)
    return plan


def _local_matrices(plan: _Plan, rotation: np.ndarray, location: np.ndarray, scale: np.ndarray | None,
                    q: np.ndarray, feats: np.ndarray, local: np.ndarray) -> np.ndarray:
    """``local`` (B, F, 4, 4) filled, in the plan's level order: ``offset @ basis`` of every bone on the
    frames of ``rotation`` (F, B, 4), ``location`` (F, B, 3) and ``scale`` (F, B, 3, or None when all
    ones); ``q`` (4, B, F) and ``feats`` (14, B, F) are work arrays (:func:`_scratch`), component-major so
    that each product is one contiguous run."""
    np.take(rotation.transpose(2, 1, 0), plan.order, axis=1, out=q, mode="clip")
    n_bones, n_frames = q.shape[1], q.shape[2]
    if n_frames == 1:   # one frame: summed as numpy sums a contiguous (B, 4) (same rounding as before)
        norm2 = np.einsum("bi,bi->b", *[np.ascontiguousarray(q[:, :, 0].T)] * 2)[:, None]
    else:
        norm2 = np.einsum("ibf,ibf->bf", q, q)
    zero = norm2 == 0.0
    if np.any(zero):  # Blender turns a zero quaternion into (0, 1, 0, 0)
        q.transpose(1, 2, 0)[zero] = (0.0, 1.0, 0.0, 0.0)
        norm2[zero] = 1.0
    for m, (k, l) in enumerate(_PAIRS):
        np.multiply(q[k], q[l], out=feats[m])
    feats[:10] *= 1.0 / norm2
    np.take(location.transpose(2, 1, 0), plan.order, axis=1, out=feats[10:13], mode="clip")
    feats[10:13, plan.connected] = 0.0
    feats[13] = 1.0
    lhs = feats.transpose(1, 2, 0)   # (B, F, 14): each bone's features frame by frame, column-major
    if n_frames == 1:   # one frame: numpy's vector path, as for a row-major (1, 14) matrix (same rounding)
        lhs = np.ascontiguousarray(lhs)
    np.matmul(lhs, plan.linear, out=local.reshape(n_bones, n_frames, 16))
    if scale is not None:
        local[..., :3, :3] *= scale[:, plan.order].transpose(1, 0, 2)[:, :, None, :]
    return local


def _forward(skel: Skeleton, pose: PoseChannels, base: np.ndarray | None) -> np.ndarray:
    """(F, B, 4, 4) pose matrices, premultiplied by ``base`` (4, 4) when given (all bones simple).

    Chained a block of :data:`_BLOCK` frames at a time in bone-major work arrays (:func:`_scratch`),
    each block then put in bone order into the result."""
    _check_pose(skel, pose)
    plan = _plan(skel)
    rotation = np.asarray(pose.rotation, float)
    location = np.asarray(pose.location, float)
    scale = np.asarray(pose.scale, float)
    scaled = bool(np.any(scale != 1.0))
    n_frames, n_bones = rotation.shape[:2]
    result = np.empty((n_frames, n_bones, 4, 4))
    if n_frames == 0:
        return result
    basis = None
    # Blocks of one size (the last one ends on the last frame, overlapping the one before): every
    # frame's matrices come out the same whatever the block (a block of a single frame would not: BLAS
    # takes its matrix-vector path for it, and rounds differently).
    n_blocks = -(-n_frames // _BLOCK)
    size = -(-n_frames // n_blocks)
    q, feats, out = _scratch(n_bones, size)
    for f0 in (min(k * size, n_frames - size) for k in range(n_blocks)):
        f1 = f0 + size
        # Each bone's local matrix, then (level by level, in place) its parent's chained one times it.
        _local_matrices(plan, rotation[f0:f1], location[f0:f1], scale[f0:f1] if scaled else None, q, feats,
                        out)
        for level, (start, stop, parents, general) in enumerate(plan.levels):
            if stop > start:
                if level == 0:
                    if base is not None:
                        np.matmul(base, out[start:stop], out=out[start:stop])
                else:
                    np.matmul(out[parents], out[start:stop], out=out[start:stop])
            for i in general:
                if basis is None:
                    basis = basis_matrices(skel, pose)
                p = int(plan.parents[i])
                parent = None if p < 0 else out[plan.slot[p]]
                out[plan.slot[i]] = _apply_parent(*_parent_transform(skel, i, parent, plan.offs[i]),
                                                  basis[f0:f1, i])
        np.take(out.transpose(1, 0, 2, 3), plan.slot, axis=1, out=result[f0:f1], mode="clip")
    return result


def pose_matrices(skel: Skeleton, pose: PoseChannels) -> np.ndarray:
    """(F, B, 4, 4) each bone's armature-space matrix on every frame (Blender's ``PoseBone.matrix``).

    Section III-B: the skeleton's segment transforms from the joint channels.
    """
    return _forward(skel, pose, None)


def world_matrices(skel: Skeleton, pose: PoseChannels) -> np.ndarray:
    """(F, B, 4, 4) world matrices: ``object_matrix @ pose_matrices`` (Section III-B).

    Correct for any object matrix, including rotated, translated and non-uniformly scaled objects.
    """
    obj = np.asarray(skel.object_matrix, float)
    if _plan(skel).all_simple:
        return _forward(skel, pose, obj)  # the chain is linear: start it from the object matrix
    mats = _forward(skel, pose, None)
    flat = mats.reshape(-1, 4, 4)
    return np.tensordot(flat, obj, axes=([1], [1])).transpose(0, 2, 1).reshape(mats.shape)


def _sub_skeleton(skel: Skeleton, bones: tuple[int, ...]) -> Skeleton:
    """The skeleton of ``bones`` (sorted, each with its parent among them or a root): the same rest data,
    re-indexed (kept in ``skel.derived``)."""
    cache = skel.derived.sub_skeletons
    hit = cache.get(bones)
    if hit is None:
        at = {b: k for k, b in enumerate(bones)}
        sel = list(bones)
        parents = [at[int(skel.parents[b])] if skel.parents[b] >= 0 else -1 for b in sel]
        hit = cache[bones] = Skeleton(
            names=[skel.names[b] for b in sel], parents=np.array(parents, int), rest=skel.rest[sel],
            tails=skel.tails[sel], rotation_modes=[skel.rotation_modes[b] for b in sel],
            connected=np.asarray(skel.connected)[sel],
            inherit_rotation=np.asarray(skel.inherit_rotation)[sel],
            inherit_scale=[skel.inherit_scale[b] for b in sel],
            local_location=np.asarray(skel.local_location)[sel], object_matrix=skel.object_matrix)
    return hit


#: :class:`ClipWorld` chains a clip in chunks of this many frames (aligned to the clip's first frame).
CLIP_CHUNK: int = 32


class ClipWorld:
    """A clip's world matrices, (F, B, 4, 4) as :func:`world_matrices` gives them, computed when first read.

    Indexing by frames (``w[i]``, ``w[a:b]``, ``w[rows]``, ``w[rows, bones]``, ...) computes only those
    frames (each at most once); :meth:`of_bones` gives some bones on every frame by chaining only them
    and their ancestors; ``np.asarray(w)`` (what a function that wants the whole array calls) computes
    the rest.  A bake reads a window of a long clip, and the feet over all of it (Sections III-B, IV):
    it needs a fraction of the clip's matrices.  Every frame comes out as the whole clip's forward
    kinematics gives it (to rounding), and the same to the bit however the clip is read (:meth:`_compute`).
    """

    ndim = 4
    dtype = np.dtype(float)

    def __init__(self, skel: Skeleton, pose: PoseChannels) -> None:
        _check_pose(skel, pose)
        self.skeleton, self.pose = skel, pose
        self.shape = (len(pose.frames), len(skel), 4, 4)
        self._rows: np.ndarray | None = None      # (F, B, 4, 4), filled where _done
        self._done = np.zeros(self.shape[0], dtype=bool)

    def __len__(self) -> int:
        return self.shape[0]

    def __array__(self, dtype=None, copy=None) -> np.ndarray:
        full = self.full()
        return full if dtype is None else full.astype(dtype, copy=False)

    def full(self) -> np.ndarray:
        """(F, B, 4, 4) every frame's matrices (computing those not read yet)."""
        if not self._done.all():
            self._compute(np.flatnonzero(~self._done))
        return self._rows

    def __getitem__(self, key):
        first = key[0] if isinstance(key, tuple) and key else key
        if first is Ellipsis or first is None:
            return self.full()[key]
        rows = np.arange(self.shape[0])[first]
        self._compute(np.atleast_1d(rows))
        return self._rows[key]

    def _compute(self, rows: np.ndarray) -> None:
        """Chain the frames ``rows`` not read yet, in the clip's fixed chunks of :data:`CLIP_CHUNK` frames
        (the last one taking a lone remainder frame): each frame is always chained with the same
        neighbours, so its matrices are the same to the bit whichever frames were read before (batched
        products round by their batch; a bake reads windows of different lengths)."""
        need = np.unique(rows[~self._done[rows]])
        if len(need) == 0:
            return
        if self._rows is None:
            self._rows = np.empty(self.shape)
        n, p = self.shape[0], self.pose
        last = max((n - 2) // CLIP_CHUNK, 0)                # the last chunk's index
        for c in np.unique(np.minimum(need // CLIP_CHUNK, last)).tolist():
            a, b = c * CLIP_CHUNK, (n if c == last else (c + 1) * CLIP_CHUNK)
            part = PoseChannels(p.frames[a:b], p.location[a:b], p.rotation[a:b], p.scale[a:b])
            self._rows[a:b] = world_matrices(self.skeleton, part)
            self._done[a:b] = True

    def of_bones(self, bones: Sequence[int] | np.ndarray) -> np.ndarray:
        """(F, len(bones), 4, 4) the matrices of ``bones`` on every frame: only they and their ancestors
        are chained (those of the frames already read are reused)."""
        bones = np.asarray(bones, dtype=int)
        if self._done.all():
            return self._rows[:, bones]
        skel = self.skeleton
        chain = set()
        for b in np.unique(bones).tolist():
            chain.add(b)
            chain.update(skel.ancestors(b))
        chain_t = tuple(sorted(chain))
        if len(chain_t) == len(skel):
            return self.full()[:, bones]
        sub = _sub_skeleton(skel, chain_t)
        p, sel = self.pose, list(chain_t)
        part = PoseChannels(p.frames, p.location[:, sel], p.rotation[:, sel], p.scale[:, sel])
        w = world_matrices(sub, part)
        at = {b: k for k, b in enumerate(chain_t)}
        return w[:, [at[int(b)] for b in bones]]


def heads_tails(mats: np.ndarray, skel: Skeleton) -> tuple[np.ndarray, np.ndarray]:
    """(F, B, 3) heads and tails from pose or world matrices (Blender's ``pose_head``/``pose_tail``).

    The tail is ``matrix @ (0, length, 0)``: the head plus the matrix's Y axis (scale included) times
    the rest length.  Section III-B: the segment end points.
    """
    heads = mats[..., :3, 3]
    tails = heads + mats[..., :3, 1] * np.asarray(skel.lengths, float)[:, None]
    return heads.copy(), tails


# ----------------------------------------------------------------------------------------------------
# Inverse: armature-space matrices back to channels.


def _rotation_size(basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Blender's ``mat4_to_loc_rot_size`` on component-major 3x3 bases (9, n): the unit quaternions
    (4, n) of their rotations and their scale (3, n), the columns' lengths, negated for a flipped basis.
    ``basis`` is overwritten (its columns made unit)."""
    n = basis.shape[1]
    sq = basis * basis
    scale = np.sqrt(sq[0:3] + sq[3:6] + sq[6:9])
    p, q, r, s = ADJUGATE_TERMS[:, [0, 3, 6]]
    neg = np.einsum("kn,kn->n", basis[:3], basis[p] * basis[q] - basis[r] * basis[s]) < 0.0
    scale[:, neg] *= -1.0
    cols = basis.reshape(3, 3, n)
    cols /= np.where(scale == 0.0, 1.0, scale)
    return cm_quaternions(basis), scale


def channels_from_orientations(rot: np.ndarray, heads: np.ndarray, at: np.ndarray, par: np.ndarray,
                               offset_rot: np.ndarray, offset_loc: np.ndarray, connected: np.ndarray
                               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Location (F, C, 3), rotation (F, C, 4) and scale (F, C, 3) channels of C fully inheriting bones
    (inverse FK, Blender's ``BKE_armature_mat_pose_to_bone`` and ``mat4_to_loc_rot_size``: the basis is
    ``inverse(parent @ offset) @ matrix``), in component-major closed form.

    ``rot`` (3, 3, F, N) and ``heads`` (3, F, N) are the armature-space orientations and heads of N bones,
    ``at`` (C,) the bones' among them and ``par`` (C,) their parents' (-1: a root); ``offset_rot``
    (3, 3, 1, C) and ``offset_loc`` (3, 1, C) the rest offsets (:func:`offset_matrices`, component-major),
    ``connected`` the positions (of C) of connected bones, whose location Blender ignores (zero).
    """
    f, c = rot.shape[2], len(at)
    r, t = rot, heads
    roots = np.flatnonzero(par < 0)
    rp, tp = r[..., par], t[..., par]
    if len(roots):
        rp[..., roots] = np.eye(3)[:, :, None, None]
        tp[..., roots] = 0.0
    n = f * c
    r, t = r[..., at].reshape(3, 3, n), t[..., at].reshape(3, n)
    rp, tp = rp.reshape(3, 3, n), tp.reshape(3, n)
    # The parent transform ``parent @ offset`` (a root's: its offset) and its inverse.
    x3 = cm_mul(rp, np.broadcast_to(offset_rot, (3, 3, f, c)).reshape(3, 3, n))
    xt = cm_apply(rp, np.broadcast_to(offset_loc, (3, f, c)).reshape(3, n)) + tp
    inv = cm_inverse(x3.reshape(9, n))[0].reshape(3, 3, n)
    basis = cm_mul(inv, r).reshape(9, n)
    loc = cm_apply(inv, t - xt).reshape(3, f, c)
    loc[..., connected] = 0.0
    quat, scale = _rotation_size(basis)
    return (loc.transpose(1, 2, 0), quat.reshape(4, f, c).transpose(1, 2, 0),
            scale.reshape(3, f, c).transpose(1, 2, 0))


def channels_from_pose_matrices(skel: Skeleton, mats: np.ndarray, frames: Sequence[float] | np.ndarray,
                                bones: np.ndarray | None = None) -> PoseChannels:
    """Local channels that reproduce armature-space matrices ``mats`` (F, B, 4, 4) (inverse FK).

    Each bone's basis is its parent transform (computed from the parent's given matrix) inverted and
    applied to its matrix, as Blender's ``BKE_armature_mat_pose_to_bone`` does, then split into
    location, rotation (unit quaternion) and scale (:func:`channels_from_orientations` for the bones
    that inherit fully).  Connected bones get a zero location (Blender ignores it).  This is how an
    edited pose (Section III-B skeleton, the synthesised anticipation pose) is turned back into
    keyable channels.

    ``bones``: only these bone indices are converted (their parents' matrices must be given); the
    others get identity channels.
    """
    mats = np.asarray(mats, dtype=float)
    n_bones = len(skel)
    if mats.ndim != 4 or mats.shape[1:] != (n_bones, 4, 4):
        raise ValueError(f"matrices have shape {mats.shape}, expected (frames, {n_bones}, 4, 4)")
    frames = np.asarray(frames, dtype=float)
    if frames.shape != (mats.shape[0],):
        raise ValueError(f"{len(frames)} frames given for {mats.shape[0]} frames of matrices")
    plan = _plan(skel)   # checks the inheritance modes
    parents, offs, simple = plan.parents, plan.offs, plan.simple
    connected = np.asarray(skel.connected, bool)
    wanted = np.ones(n_bones, bool)
    if bones is not None:
        wanted[:] = False
        wanted[np.asarray(bones, int)] = True
    # The others keep identity channels (what an identity basis decomposes into, exactly).
    out = PoseChannels.rest_pose(n_bones, frames)
    idx = np.flatnonzero(simple & wanted)
    if len(idx):
        rot = np.ascontiguousarray(mats[..., :3, :3].transpose(2, 3, 0, 1))
        heads = np.ascontiguousarray(mats[..., :3, 3].transpose(2, 0, 1))
        loc, quat, scale = channels_from_orientations(
            rot, heads, idx, parents[idx], offs[idx, :3, :3].transpose(1, 2, 0)[:, :, None],
            offs[idx, :3, 3].T[:, None], np.flatnonzero(connected[idx]))
        out.location[:, idx], out.rotation[:, idx], out.scale[:, idx] = loc, quat, scale
    general = np.flatnonzero(~simple & wanted)
    for i in general:
        p = int(parents[i])
        rotscale, loc_mat, post_scale = _parent_transform(skel, i, None if p < 0 else mats[:, p], offs[i])
        m = mats[:, i].copy()
        m[:, :3, :3] /= np.where(post_scale == 0.0, 1.0, post_scale)[:, None, :]
        b = affine_inverse(np.broadcast_to(rotscale, m.shape)) @ m
        lm = np.broadcast_to(loc_mat, m.shape)
        out.location[:, i] = (inverse3(lm[:, :3, :3]) @ (m[:, :3, 3] - lm[:, :3, 3])[..., None])[..., 0]
        basis = np.ascontiguousarray(b[:, :3, :3].reshape(-1, 9).T)
        quat, scale = _rotation_size(basis)
        out.rotation[:, i], out.scale[:, i] = quat.T, scale.T
    out.location[:, connected] = 0.0
    return out


__all__ = [
    "INHERIT_SCALE_MODES",
    "basis_matrices",
    "channels_from_orientations",
    "channels_from_pose_matrices",
    "depth_levels",
    "heads_tails",
    "offset_matrices",
    "pose_matrices",
    "world_matrices",
]
