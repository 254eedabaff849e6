"""A MANO-compatible hand layer in torch, and a safe loader for the official model file.

The layer implements the published MANO equations (Romero, Tzionas & Black, "Embodied Hands",
SIGGRAPH Asia 2017, with SMPL's linear blend skinning, Loper et al. 2015):

    v_shaped = v_template + shapedirs . betas                      (V, 3)
    J        = J_regressor @ v_shaped                               (16, 3) rest joints
    R_j      = rodrigues(theta_j)                                   j = 0..15 (0: global_orient)
    v_posed  = v_shaped + posedirs . vec(R_1..15 - I)               135 pose features
    G_j      = G_parent(j) @ [R_j | J_j - J_parent(j)],  G_0 = [R_0 | J_0]
    v        = sum_j w_vj (G_j @ [I | -J_j]) @ v_posed + transl

so the global orientation rotates everything about the root (wrist) joint, and posed joints
are the translations of G_j (+ transl). Pose vectors are MANO's: 15 joints x axis-angle in
the rest frame's axes; ``pose_space="pca"`` takes ``k <= 45`` coefficients of
``hands_components``. With ``flat_hand_mean=False`` ``hands_mean`` is added to the pose (MANO's
default); the default here is ``True``, so a zero pose is the flat template.

Keypoints (21): the 16 joints in MANO order, then the fingertip vertices of the thumb, index,
middle, ring and little finger (``hand_asset.KEYPOINT_NAMES``).

The official ``MANO_RIGHT.pkl`` (https://mano.is.tue.mpg.de, MANO licence, never shipped) is
a Python 2 pickle holding chumpy objects; :func:`load_mano_pickle` reads it with a restricted
unpickler that never imports chumpy and never runs pickled code. The open asset of
``hand_asset.py`` is written in the same structure and read by the same function.
"""

from __future__ import annotations

import io
import os
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from cograsp.datagen import hand_asset as asset
from cograsp.errors import ConfigError, DataError, MeshError
from cograsp.extras import require

torch = require("torch", extra="train")

MANO_ENV = "COGRASP_MANO_MODEL"
MANO_SOURCE = (
    "MANO is not shipped with cograsp: register and download MANO_RIGHT.pkl from "
    "https://mano.is.tue.mpg.de (under its own licence), then pass --mano-model PATH "
    f"or set {MANO_ENV}=PATH"
)
N_POSE = 45
# Below this rotation angle (radians) Rodrigues' formula uses its Taylor expansion.
SMALL_ANGLE = 1e-4

REQUIRED_KEYS = (
    "v_template",
    "f",
    "weights",
    "J_regressor",
    "kintree_table",
    "shapedirs",
    "posedirs",
    "hands_components",
    "hands_mean",
)

# --- Restricted unpickling --------------------------------------------------------------------


class _ChumpyStub:
    """Stands in for any chumpy class: keeps the pickled state, runs nothing."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _SparseStub:
    """Stands in for scipy.sparse matrix classes: keeps the pickled attribute dict."""

    format = "csc"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.state: Any = None

    def __setstate__(self, state: Any) -> None:
        self.state = state


class _CscStub(_SparseStub):
    format = "csc"


class _CsrStub(_SparseStub):
    format = "csr"


def _numpy_globals() -> dict[tuple[str, str], Any]:
    reconstruct = np.ndarray.__reduce__(np.zeros(1))[0]  # numpy's own array rebuilder
    scalar = np.float64(0).__reduce__()[0]
    out: dict[tuple[str, str], Any] = {}
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray"):
        out[(mod, "_reconstruct")] = reconstruct
        out[(mod, "scalar")] = scalar
    out[("numpy", "ndarray")] = np.ndarray
    out[("numpy", "dtype")] = np.dtype
    return out


def _allowed_globals() -> dict[tuple[str, str], Any]:
    import codecs
    import copyreg

    allowed = _numpy_globals()
    # Python 3 writes bytes in protocol-2 pickles as codecs.encode(str, "latin1")
    allowed[("_codecs", "encode")] = codecs.encode
    # old-style object reconstruction: only ever applied to the classes allowed here
    allowed[("copy_reg", "_reconstructor")] = copyreg._reconstructor
    allowed[("copyreg", "_reconstructor")] = copyreg._reconstructor
    for mod in ("__builtin__", "builtins"):
        allowed[(mod, "object")] = object
        # plain containers chumpy keeps in its state; building them runs no user code
        allowed[(mod, "set")] = set
        allowed[(mod, "frozenset")] = frozenset
    for mod in ("scipy.sparse.csc", "scipy.sparse._csc", "scipy.sparse.compressed"):
        allowed[(mod, "csc_matrix")] = _CscStub
        allowed[(mod, "csc_array")] = _CscStub
    for mod in ("scipy.sparse.csr", "scipy.sparse._csr", "scipy.sparse.compressed"):
        allowed[(mod, "csr_matrix")] = _CsrStub
        allowed[(mod, "csr_array")] = _CsrStub
    return allowed


class _RestrictedUnpickler(pickle.Unpickler):
    def __init__(self, file: io.BufferedIOBase, path: Path) -> None:
        super().__init__(file, encoding="latin1")
        self._path = path
        self._allowed = _allowed_globals()

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in self._allowed:
            return self._allowed[(module, name)]
        if module == "chumpy" or module.startswith("chumpy."):
            return _ChumpyStub
        raise DataError(
            f"{self._path}: refusing to load: the pickle asks for the global "
            f"{module}.{name}, which a MANO model file never needs"
        )


def _to_array(key: str, value: Any, path: Path) -> Any:
    """Turn chumpy and scipy stubs into numpy / scipy values; leave the rest."""
    import scipy.sparse as sp

    if isinstance(value, _ChumpyStub):
        state = value.state
        if isinstance(state, dict) and isinstance(state.get("x"), np.ndarray):
            return np.asarray(state["x"])
        raise DataError(
            f"{path}: {key!r} is a chumpy expression without a stored value "
            "(no 'x' in its state); re-save the model with plain arrays"
        )
    if isinstance(value, _SparseStub):
        state = value.state if isinstance(value.state, dict) else {}
        try:
            data, indices, indptr = state["data"], state["indices"], state["indptr"]
            shape = tuple(state.get("_shape", state.get("shape")))
        except (KeyError, TypeError):
            raise DataError(
                f"{path}: {key!r} is a sparse matrix without data/indices/indptr/shape in its state"
            ) from None
        cls = sp.csc_matrix if value.format == "csc" else sp.csr_matrix
        return cls((np.asarray(data), np.asarray(indices), np.asarray(indptr)), shape=shape)
    return value


def load_mano_pickle(path: Path | str) -> dict[str, Any]:
    """Read a MANO model pickle (the official ``MANO_RIGHT.pkl`` or the open asset) into a dict
    of numpy arrays (``J_regressor`` as a scipy.sparse matrix), without chumpy and without
    executing pickled code: only numpy array/dtype reconstruction, scipy sparse matrices and
    chumpy value objects may appear; anything else raises :class:`DataError`."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such MANO model file. {MANO_SOURCE}")
    try:
        with open(path, "rb") as fh:
            data = _RestrictedUnpickler(fh, path).load()
    except DataError:
        raise
    except (pickle.UnpicklingError, EOFError, ValueError, TypeError, AttributeError) as exc:
        raise DataError(f"{path}: not a readable MANO model pickle ({exc})") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: a MANO model pickle holds a dict, found {type(data).__name__}")
    out = {str(k): _to_array(str(k), v, path) for k, v in data.items()}
    missing = [k for k in REQUIRED_KEYS if k not in out]
    if missing:
        raise DataError(f"{path}: not a MANO model: missing {', '.join(missing)}")
    return out


def _check_shapes(data: dict[str, Any], path: Path) -> None:
    """Report every shape mismatch of a loaded model at once."""
    n = np.shape(data["v_template"])[0]
    expect = {
        "v_template": (n, 3),
        "weights": (n, 16),
        "J_regressor": (16, n),
        "kintree_table": (2, 16),
        "posedirs": (n, 3, 135),
        "hands_components": (45, 45),
        "hands_mean": (45,),
    }
    problems = [
        f"{k} has shape {tuple(np.shape(data[k]))}, expected {s}"
        for k, s in expect.items()
        if tuple(np.shape(data[k])) != s
    ]
    sd = tuple(np.shape(data["shapedirs"]))
    if len(sd) != 3 or sd[:2] != (n, 3):
        problems.append(f"shapedirs has shape {sd}, expected ({n}, 3, n_betas)")
    f = np.shape(data["f"])
    if len(f) != 2 or f[1] != 3:
        problems.append(f"f has shape {f}, expected (F, 3)")
    if problems:
        raise DataError(f"{path}: " + "; ".join(problems))


# --- Closing the surface at the wrist ---------------------------------------------------------

WRIST_LOOP_WEIGHT = 0.5  # a boundary loop is the wrist opening when its vertices' mean wrist
# skinning weight is at least this (MANO's wrist ring is skinned to the wrist joint)


def wrist_cap(faces: np.ndarray, weights: np.ndarray, source: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """The wrist opening of a hand surface and the faces that close it.

    faces : (F, 3) int64 triangles; weights : (V, 16) skinning weights; source : the model
    file (named in errors). MANO's surface is open at the wrist (one boundary loop); the
    open asset is closed. Returns ``loop`` (k,) int64, the boundary vertices in order (empty
    when the surface is closed), and ``cap`` (k, 3) int64, a fan of faces from the loop's
    centroid, which is the extra vertex with index V (:meth:`HandModel.closed_vertices`
    appends it), wound like the faces around it so the closed surface is consistently
    oriented.

    Raises MeshError naming the file and the open edges when the surface cannot be closed
    this way: edges shared by more than two faces, a boundary vertex on two loops, or
    boundary loops other than the wrist.
    """
    faces = np.asarray(faces, np.int64)
    n_vertices = len(weights)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    key = np.sort(directed, axis=1)
    uniq, inverse, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    if (count > 2).any():
        bad = uniq[count > 2]
        raise MeshError(
            f"{source}: the hand surface cannot be closed: {len(bad)} edge(s) shared by more "
            f"than two faces, e.g. {bad[:8].tolist()}"
        )
    open_edges = directed[count[inverse.reshape(-1)] == 1]  # (k, 2) a -> b as wound
    if len(open_edges) == 0:
        return np.zeros(0, np.int64), np.zeros((0, 3), np.int64)
    following: dict[int, int] = {}
    for a, b in open_edges.tolist():
        if a in following:
            raise MeshError(
                f"{source}: the hand surface cannot be closed: vertex {a} lies on two "
                f"boundary loops; open edges {_edges_text(open_edges)}"
            )
        following[a] = b
    loops = []
    unseen = set(following)
    while unseen:
        start = min(unseen)
        loop = [start]
        unseen.discard(start)
        nxt = following[start]
        while nxt != start:
            if nxt not in unseen:  # a path that does not come back: not a loop
                raise MeshError(
                    f"{source}: the hand surface cannot be closed: its boundary does not "
                    f"form loops; open edges {_edges_text(open_edges)}"
                )
            loop.append(nxt)
            unseen.discard(nxt)
            nxt = following[nxt]
        loops.append(np.array(loop, np.int64))
    wrist_weight = [float(np.asarray(weights)[lp, 0].mean()) for lp in loops]
    best = int(np.argmax(wrist_weight))
    others = [lp for k, lp in enumerate(loops) if k != best]
    if wrist_weight[best] < WRIST_LOOP_WEIGHT:
        others = loops
    if others:
        edges = np.concatenate([np.stack([lp, np.roll(lp, -1)], axis=1) for lp in others])
        raise MeshError(
            f"{source}: the hand surface cannot be closed: {len(others)} hole(s) other than "
            f"the wrist ({len(edges)} open edges: {_edges_text(edges)}); only the wrist "
            "opening is capped"
        )
    loop = loops[best]
    # boundary edge a -> b belongs to a face wound a -> b; the cap face runs b -> a -> centre
    cap = np.stack([np.roll(loop, -1), loop, np.full(len(loop), n_vertices)], axis=1)
    return loop, cap


def _edges_text(edges: np.ndarray, limit: int = 12) -> str:
    shown = ", ".join(f"{a}-{b}" for a, b in np.asarray(edges)[:limit].tolist())
    return shown + (f", ... ({len(edges)} in all)" if len(edges) > limit else "")


# --- Joint limits -----------------------------------------------------------------------------


@dataclass(frozen=True)
class JointLimits:
    """Per-DoF bounds of the 15 finger joints in anatomical joint frames.

    frames : (15, 3, 3) float64; columns = unit [flex, radial, twist] axes of each joint in
        the model's rest frame (``hand_asset.anatomical_frames``)
    lower, upper : (15, 3) float64 radians, bounds on the local axis-angle components
    """

    frames: np.ndarray
    lower: np.ndarray
    upper: np.ndarray

    def to_local(self, pose: np.ndarray) -> np.ndarray:
        """MANO pose (..., 45) -> local components (..., 15, 3) radians."""
        return asset.axis_angle_to_local(np.asarray(pose, dtype=np.float64), self.frames)

    def from_local(self, local: np.ndarray) -> np.ndarray:
        """Local components (..., 15, 3) -> MANO pose (..., 45)."""
        return asset.local_to_axis_angle(np.asarray(local, dtype=np.float64), self.frames)

    def contains(self, pose: np.ndarray, atol: float = 1e-9) -> np.ndarray:
        """(...,) bool: every DoF of ``pose`` (..., 45) within its bounds."""
        local = self.to_local(pose)
        return ((local >= self.lower - atol) & (local <= self.upper + atol)).all(axis=(-1, -2))

    def sample(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """(n, 45) float64 poses uniform in the box of local bounds."""
        local = rng.uniform(self.lower, self.upper, size=(n, 15, 3))
        return self.from_local(local)

    def penalty(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,) sum of squared excursions (radians^2) of ``pose`` (B, 45) outside the bounds;
        zero inside, differentiable, for use as an optimisation penalty."""
        frames = torch.as_tensor(self.frames, dtype=pose.dtype, device=pose.device)
        lo = torch.as_tensor(self.lower, dtype=pose.dtype, device=pose.device)
        hi = torch.as_tensor(self.upper, dtype=pose.dtype, device=pose.device)
        local = torch.einsum("jba,njb->nja", frames, pose.reshape(-1, 15, 3))
        excess = torch.relu(lo - local) + torch.relu(local - hi)
        return (excess * excess).sum(dim=(1, 2))


# --- The layer --------------------------------------------------------------------------------


class HandOutput(NamedTuple):
    """One batch of posed hands, all float tensors in the output frame, metres.

    vertices : (B, V, 3); joints : (B, 16, 3) MANO order; keypoints : (B, 21, 3) joints then
    fingertips (thumb, index, middle, ring, pinky); joint_transforms : (B, 16, 4, 4)
    ``output_from_joint``: rotation = the joint's accumulated rotation, translation = the
    posed joint, so ``joint_transforms[:, j] @ [p - J_rest_j, 1]`` maps a rest point ``p``
    rigidly attached to joint ``j``.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    keypoints: torch.Tensor
    joint_transforms: torch.Tensor


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (..., 3) axis-angle (radians) -> (..., 3, 3) rotation matrices; smooth and
    differentiable at zero (Taylor expansion below SMALL_ANGLE)."""
    theta2 = (aa * aa).sum(dim=-1, keepdim=True)
    small = theta2 < SMALL_ANGLE**2
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    x, y, z = aa.unbind(dim=-1)
    zero = torch.zeros_like(x)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1).reshape(*aa.shape, 3)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(k)
    return eye + a[..., None] * k + b[..., None] * (k @ k)


def resolve_model_path(mano_model: Path | str | None = None) -> Path | None:
    """The user's MANO file: ``mano_model`` (``--mano-model``), else ``$COGRASP_MANO_MODEL``,
    else ``None`` (use the open asset). A named file that does not exist is an error."""
    chosen = mano_model if mano_model is not None else os.environ.get(MANO_ENV) or None
    if chosen is None:
        return None
    path = Path(chosen).expanduser()
    if not path.is_file():
        raise DataError(f"{path}: MANO model file not found. {MANO_SOURCE}")
    return path


def default_model_path(mano_model: Path | str | None = None, cache_dir: Path | str | None = None) -> Path:
    """The file :meth:`HandModel.default` loads: :func:`resolve_model_path`, else the open asset
    (generated into ``cache_dir`` / ``$COGRASP_HOME/hand`` on first use)."""
    path = resolve_model_path(mano_model)
    return asset.ensure_asset(cache_dir) if path is None else path


class HandModel:
    """A MANO-format hand: tensors of one model file and the batched forward pass.

    Attributes (torch tensors unless noted; V vertices, F faces):
    v_template (V, 3), shapedirs (V, 3, n_betas), posedirs (135, 3V), J_regressor (16, V),
    weights (V, 16), parents (16,) int64 (root -1), faces (F, 3) int64, palm_faces (P,)
    int64 face indices, fingertip_ids (5,) int64 (thumb, index, middle, ring, pinky),
    hands_components (45, 45) rows = PCA directions, hands_mean (45,); ``joint_limits``
    (:class:`JointLimits`, numpy); ``source`` (the file); ``is_official`` (bool);
    ``wrist_loop`` (k,) int64 boundary vertices of the wrist opening (empty for a closed
    surface) and ``closed_faces`` (F + k, 3) int64, the faces plus the wrist cap, indexing
    :meth:`closed_vertices` (a watertight surface for containment tests).
    """

    def __init__(
        self,
        data: dict[str, Any],
        source: Path,
        *,
        dtype: torch.dtype = torch.float32,
        flat_hand_mean: bool = True,
    ) -> None:
        if dtype not in (torch.float32, torch.float64):
            raise ConfigError(f"hand model dtype must be float32 or float64, got {dtype}")
        _check_shapes(data, source)
        self.source = Path(source)
        self.dtype = dtype
        self.flat_hand_mean = bool(flat_hand_mean)
        self.is_official = "cograsp_asset" not in data
        v_template = np.asarray(data["v_template"], dtype=np.float64)
        n = len(v_template)
        regressor = data["J_regressor"]
        regressor = np.asarray(
            regressor.toarray() if hasattr(regressor, "toarray") else regressor, dtype=np.float64
        )
        weights = np.asarray(data["weights"], dtype=np.float64)
        faces = np.asarray(data["f"], dtype=np.int64)
        kintree = np.asarray(data["kintree_table"], dtype=np.int64)
        parents = self._parents(kintree, source)
        rest_joints = regressor @ v_template
        if "palm_faces" in data:
            palm = np.asarray(data["palm_faces"], dtype=np.int64)
        else:
            palm = asset.palm_faces_from_template(v_template, faces, weights, rest_joints)
        if "fingertip_ids" in data:
            tips = np.asarray(data["fingertip_ids"], dtype=np.int64)
        elif n == 778:
            tips = np.array(asset.MANO_FINGERTIP_IDS, dtype=np.int64)
        else:
            tips = asset.fingertips_from_template(v_template, weights, rest_joints)
        loop, cap = wrist_cap(faces, weights, source)
        frames = asset.anatomical_frames(rest_joints)
        self.joint_limits = JointLimits(
            frames, asset.LIMITS_LOWER.copy(), asset.LIMITS_UPPER.copy()
        )

        def t(x: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.ascontiguousarray(x), dtype=dtype)

        self.v_template = t(v_template)
        self.shapedirs = t(np.asarray(data["shapedirs"], dtype=np.float64))
        posedirs = np.asarray(data["posedirs"], dtype=np.float64)
        self.posedirs = t(posedirs.reshape(n * 3, -1).T)  # (135, 3V)
        self.J_regressor = t(regressor)
        self.weights = t(weights)
        self.parents = torch.as_tensor(parents, dtype=torch.int64)
        self._parent_list = [int(x) for x in parents]
        self.faces = torch.as_tensor(faces, dtype=torch.int64)
        self.wrist_loop = torch.as_tensor(loop, dtype=torch.int64)
        self.closed_faces = torch.as_tensor(np.concatenate([faces, cap]), dtype=torch.int64)
        self.palm_faces = torch.as_tensor(palm, dtype=torch.int64)
        self.fingertip_ids = torch.as_tensor(tips, dtype=torch.int64)
        self.hands_components = t(np.asarray(data["hands_components"], dtype=np.float64))
        self.hands_mean = t(np.asarray(data["hands_mean"], dtype=np.float64).reshape(45))

    @staticmethod
    def _parents(kintree: np.ndarray, source: Path) -> np.ndarray:
        ids = kintree[1]
        col_of = {int(j): c for c, j in enumerate(ids)}
        parents = np.full(16, -1, dtype=np.int64)
        for c, j in enumerate(ids):
            p = int(kintree[0, c])
            parents[int(j)] = -1 if p not in col_of else int(ids[col_of[p]])
        if not np.array_equal(parents, asset.PARENTS):
            raise DataError(
                f"{source}: kinematic tree {parents.tolist()} is not MANO's "
                f"{asset.PARENTS.tolist()}"
            )
        return parents

    # -- construction --------------------------------------------------------------------------

    @classmethod
    def from_file(
        cls, path: Path | str, *, dtype: torch.dtype = torch.float32, flat_hand_mean: bool = True
    ) -> HandModel:
        """Load a MANO-format pickle (official ``MANO_RIGHT.pkl`` or the open asset)."""
        path = Path(path)
        return cls(load_mano_pickle(path), path, dtype=dtype, flat_hand_mean=flat_hand_mean)

    @classmethod
    def default(
        cls,
        cache_dir: Path | str | None = None,
        *,
        mano_model: Path | str | None = None,
        dtype: torch.dtype = torch.float32,
        flat_hand_mean: bool = True,
    ) -> HandModel:
        """The user's MANO file (``mano_model`` or ``$COGRASP_MANO_MODEL``) if given, else the
        open asset (generated into ``cache_dir`` / ``$COGRASP_HOME/hand`` on first use)."""
        path = default_model_path(mano_model, cache_dir)
        return cls.from_file(path, dtype=dtype, flat_hand_mean=flat_hand_mean)

    # -- properties ----------------------------------------------------------------------------

    @property
    def n_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def n_betas(self) -> int:
        return int(self.shapedirs.shape[2])

    def rest_joints(self, betas: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 16, 3) (or (1, 16, 3) without betas) rest joints ``J_regressor @ v_shaped``."""
        v = self._shaped(betas if betas is not None else self._zeros(1, self.n_betas))
        return torch.einsum("jv,bvc->bjc", self.J_regressor, v)

    def grasp_pose(self, name: str) -> np.ndarray:
        """(45,) float64 MANO pose of a GRASP-taxonomy prototype for this model's frames
        (``hand_asset.GRASP_TYPES_LOCAL`` mapped through ``joint_limits.frames``)."""
        if name not in asset.GRASP_TYPES_LOCAL:
            raise ConfigError(
                f"unknown grasp type {name!r}; known: {', '.join(sorted(asset.GRASP_TYPES_LOCAL))}"
            )
        return self.joint_limits.from_local(asset.GRASP_TYPES_LOCAL[name])

    def to(
        self, device: torch.device | str | None = None, dtype: torch.dtype | None = None
    ) -> HandModel:
        """Move every float tensor to ``device`` / ``dtype`` (in place); returns self."""
        for name, value in vars(self).items():
            if isinstance(value, torch.Tensor):
                kw: dict[str, Any] = {"device": device}
                if dtype is not None and value.is_floating_point():
                    kw["dtype"] = dtype
                setattr(self, name, value.to(**kw))
        if dtype is not None:
            self.dtype = dtype
        return self

    # -- forward -------------------------------------------------------------------------------

    def _zeros(self, b: int, n: int) -> torch.Tensor:
        return torch.zeros(b, n, dtype=self.dtype, device=self.v_template.device)

    def _shaped(self, betas: torch.Tensor) -> torch.Tensor:
        k = betas.shape[1]
        if k > self.n_betas:
            raise ConfigError(f"betas has {k} entries; the model has {self.n_betas}")
        return self.v_template + torch.einsum("vck,bk->bvc", self.shapedirs[:, :, :k], betas)

    def full_pose(self, pose: torch.Tensor, pose_space: str = "axis_angle") -> torch.Tensor:
        """(B, 45) axis-angle finger pose from ``pose`` ((B, 45) axis-angle or (B, k<=45) PCA
        coefficients), including ``hands_mean`` unless ``flat_hand_mean``."""
        if pose_space == "axis_angle":
            if pose.shape[1] != N_POSE:
                raise ConfigError(f"axis-angle pose has {pose.shape[1]} entries, expected 45")
            full = pose
        elif pose_space == "pca":
            k = pose.shape[1]
            if not 1 <= k <= N_POSE:
                raise ConfigError(f"PCA pose has {k} coefficients, expected 1..45")
            full = pose @ self.hands_components[:k]
        else:
            raise ConfigError(f"pose_space must be 'axis_angle' or 'pca', got {pose_space!r}")
        return full if self.flat_hand_mean else full + self.hands_mean

    def forward(
        self,
        pose: torch.Tensor | None = None,
        betas: torch.Tensor | None = None,
        global_orient: torch.Tensor | None = None,
        transl: torch.Tensor | None = None,
        pose_space: str = "axis_angle",
    ) -> HandOutput:
        """Pose a batch of hands.

        pose : (B, 45) axis-angle radians (rest-frame axes, joints 1..15) or (B, k) PCA
            coefficients with ``pose_space="pca"``; betas : (B, <=n_betas); global_orient :
            (B, 3) axis-angle about the wrist joint; transl : (B, 3) metres. Missing inputs are
            zeros; B comes from the first given. Returns :class:`HandOutput`.
        """
        given = [x for x in (pose, betas, global_orient, transl) if x is not None]
        b = given[0].shape[0] if given else 1
        for name, x in (
            ("pose", pose),
            ("betas", betas),
            ("global_orient", global_orient),
            ("transl", transl),
        ):
            if x is not None and (x.dim() != 2 or x.shape[0] != b):
                raise ConfigError(f"{name} must be (B, n) with B={b}, got {tuple(x.shape)}")
        pose = pose if pose is not None else self._zeros(b, N_POSE)
        betas = betas if betas is not None else self._zeros(b, self.n_betas)
        global_orient = global_orient if global_orient is not None else self._zeros(b, 3)
        transl = transl if transl is not None else self._zeros(b, 3)
        if global_orient.shape[1] != 3 or transl.shape[1] != 3:
            raise ConfigError("global_orient and transl must be (B, 3)")

        full = torch.cat([global_orient, self.full_pose(pose, pose_space)], dim=1)
        rot = axis_angle_to_matrix(full.reshape(b, 16, 3))  # (B, 16, 3, 3)
        v_shaped = self._shaped(betas)
        joints_rest = torch.einsum("jv,bvc->bjc", self.J_regressor, v_shaped)
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        features = (rot[:, 1:] - eye).reshape(b, 135)
        v_posed = v_shaped + (features @ self.posedirs).reshape(b, -1, 3)

        # kinematic chain (MANO's parents precede their children)
        rel = joints_rest.clone()
        rel[:, 1:] = joints_rest[:, 1:] - joints_rest[:, self.parents[1:]]
        local = torch.cat([rot, rel[..., None]], dim=-1)  # (B, 16, 3, 4)
        bottom = torch.tensor([0, 0, 0, 1], dtype=rot.dtype, device=rot.device)
        local = torch.cat([local, bottom.expand(b, 16, 1, 4)], dim=-2)
        chain = [local[:, 0]]
        for j in range(1, 16):
            chain.append(chain[self._parent_list[j]] @ local[:, j])
        world = torch.stack(chain, dim=1)  # (B, 16, 4, 4) output_from_joint (before transl)
        # skinning transforms: remove the rest joint position
        skin = world.clone()
        skin[..., :3, 3] = world[..., :3, 3] - (world[..., :3, :3] @ joints_rest[..., None])[..., 0]
        blended = torch.einsum("vj,bjrc->bvrc", self.weights, skin)  # (B, V, 4, 4)
        verts = (blended[..., :3, :3] @ v_posed[..., None])[..., 0] + blended[..., :3, 3]
        verts = verts + transl[:, None]
        joints = world[..., :3, 3] + transl[:, None]
        out_tf = world.clone()
        out_tf[..., :3, 3] = joints
        keypoints = torch.cat([joints, verts[:, self.fingertip_ids]], dim=1)
        return HandOutput(verts, joints, keypoints, out_tf)

    __call__ = forward

    def closed_vertices(self, vertices):
        """Vertices (..., V, 3) (torch or numpy) with the wrist cap's centre (the mean of the
        wrist loop) appended, (..., V + 1, 3), for :attr:`closed_faces`; unchanged when the
        surface is closed."""
        if len(self.wrist_loop) == 0:
            return vertices
        loop = self.wrist_loop.cpu().numpy() if isinstance(vertices, np.ndarray) else self.wrist_loop
        if isinstance(vertices, np.ndarray):
            centre = vertices[..., loop, :].mean(axis=-2, keepdims=True)
            return np.concatenate([vertices, centre], axis=-2)
        centre = vertices[..., loop.to(vertices.device), :].mean(dim=-2, keepdim=True)
        return torch.cat([vertices, centre], dim=-2)

    def approach(self, vertices: torch.Tensor) -> torch.Tensor:
        """(B, 3) hand approach a_h: the normalised mean of the unit normals of the palm faces
        of ``vertices`` (B, V, 3); it points out of the palm."""
        tri = vertices[:, self.faces[self.palm_faces]]  # (B, P, 3, 3)
        n = torch.linalg.cross(tri[:, :, 1] - tri[:, :, 0], tri[:, :, 2] - tri[:, :, 0], dim=-1)
        n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
        mean = n.mean(dim=1)
        return mean / mean.norm(dim=-1, keepdim=True).clamp_min(1e-20)


def save_hand_figure(path: Path | str, model: HandModel, poses: dict[str, np.ndarray]) -> Path:
    """Write a PNG of ``model`` in each named pose ((45,) axis-angle), seen from the back of
    the hand and from the radial side (matplotlib, Agg)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    path = Path(path)
    names = list(poses)
    fig = plt.figure(figsize=(4.2 * len(names), 7.6))
    faces = model.faces.numpy()
    palm = np.zeros(len(faces), dtype=bool)
    palm[model.palm_faces.numpy()] = True
    light = np.array([0.35, -0.45, 0.82])
    for col, name in enumerate(names):
        pose = torch.as_tensor(poses[name], dtype=model.dtype)[None]
        with torch.no_grad():
            out = model.forward(pose=pose)
        v = out.vertices[0].double().numpy()
        a_h = model.approach(out.vertices)[0].double().numpy()
        tri = v[faces]
        centre = v.mean(axis=0)
        for row, (elev, azim) in enumerate(((90, -90), (5, -60))):
            ax = fig.add_subplot(2, len(names), row * len(names) + col + 1, projection="3d")
            n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            shade = 0.35 + 0.65 * np.abs(n @ light)
            colour = shade[:, None] * np.array([0.93, 0.76, 0.64])
            colour[palm] = shade[palm, None] * np.array([0.55, 0.70, 0.95])
            ax.add_collection3d(Poly3DCollection(tri, facecolors=colour, linewidths=0.0))
            kp = out.keypoints[0].double().numpy()
            ax.scatter(*kp.T, c="crimson", s=6, depthshade=False)
            palm_c = tri[palm].mean(axis=(0, 1))
            ax.quiver(*palm_c, *(0.06 * a_h), color="navy", linewidth=1.5)
            half = 0.1
            ax.set_xlim(centre[0] - half, centre[0] + half)
            ax.set_ylim(centre[1] - half, centre[1] + half)
            ax.set_zlim(centre[2] - half, centre[2] + half)
            ax.set_box_aspect((1, 1, 1))
            ax.view_init(elev, azim)
            ax.set_axis_off()
            if row == 0:
                ax.set_title(name.replace("_", " "))
    fig.suptitle("cograsp open hand asset (palm faces blue, a_h arrow, 21 keypoints red)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
