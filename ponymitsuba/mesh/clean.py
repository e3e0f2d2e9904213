"""Make a user's mesh usable for rigging and rendering: one closed, manifold,
outward-oriented surface, optionally decimated or remeshed.

The rig works on the cleaned mesh, but the user wants *their* mesh posed, in
*their* vertex order. So cleaning tracks vertex identity: every vertex carries
its input index through pymeshlab as the per-vertex scalar (merging keeps one
vertex's scalar; decimation and remeshing interpolate it, which the position
check below catches), and every input vertex gets barycentric coordinates on
the cleaned surface so that per-vertex results transfer back to all of them.

Steps, in order (each one recorded in the report):
merge close vertices -> remove duplicate faces -> remove zero-area faces ->
remove unreferenced vertices -> [drop dangling fins -> repair non-manifold
edges/vertices] -> [keep largest component] -> [close holes] -> [orient
coherently, then outward] -> [decimate | remesh] -> final tidy.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pymeshlab
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from ponymitsuba.errors import MeshError
from ponymitsuba.mesh.io import validate_mesh
from ponymitsuba.mesh.meshlab import decimate, isotropic_remesh
from ponymitsuba.mesh.types import TriMesh

# ===================================================================== options


@dataclass
class CleanOptions:
    """What `clean_mesh` may do to the mesh."""

    merge_threshold: float = 1e-6
    """Vertices closer than this fraction of the bounding-box diagonal are merged.
    Tiny by default: it glues split/duplicated vertices, never real detail.
    0 merges only bit-identical positions."""

    close_holes_max_edges: int = 30
    """Holes bounded by at most this many edges are filled (no new vertices).
    Larger openings are probably meant (or need a human); 0 disables."""

    repair_nonmanifold: bool = True
    """Drop dangling fins, then let pymeshlab remove faces on non-manifold edges
    and split non-manifold vertices. Hole closing and orientation need this."""

    orient: bool = True
    """Make the winding coherent, then outward (positive signed volume per component)."""

    target_faces: int | None = None
    """Reduce to about this many faces (quadric edge collapse), or with `remesh`
    set the isotropic edge length that gives about this many. None: keep."""

    optimal_placement: bool = True
    """Decimation places each collapsed edge's vertex where the quadric error is least (a new
    vertex); False keeps one of the edge's two vertices, so every vertex of the result is one of
    the input's (`cleaned_to_input` has no -1) and a posed copy of the input indexes it."""

    remesh: bool = False
    """Isotropic remeshing (uniform triangles) instead of decimation. All
    vertices become new (`cleaned_to_input` is -1 nearly everywhere)."""

    keep_largest_component: bool = False
    """Discard every connected component but the one with the most faces
    (stray debris in scans). Discarded input vertices still get a transfer
    target: the closest point on the kept surface."""


# ====================================================================== report


@dataclass
class MeshStats:
    """Topology of one mesh state, from pymeshlab's measures plus edge counts.

    `non_manifold_edges` is counted here (edges with more than two faces):
    pymeshlab's count of them varies from call to call on the same mesh.
    """

    vertices: int
    faces: int
    boundary_edges: int
    non_manifold_edges: int
    non_manifold_vertices: int
    connected_components: int
    holes: int  # pymeshlab gives -1 when the mesh is not two-manifold
    zero_area_faces: int
    duplicate_faces: int
    is_watertight: bool  # every edge has exactly two faces
    is_oriented: bool  # no directed edge is used twice (coherent winding)
    signed_volume: float  # > 0 for a closed, outward-oriented surface

    @classmethod
    def of(cls, mesh: TriMesh) -> MeshStats:
        topo = topology(mesh)
        v, f = mesh.vertices, mesh.faces
        _, counts = np.unique(_undirected_edges(f), axis=0, return_counts=True)
        directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        _, dcounts = np.unique(directed, axis=0, return_counts=True)
        diag = _diagonal(v)
        return cls(
            vertices=mesh.num_vertices,
            faces=mesh.num_faces,
            boundary_edges=topo["boundary_edges"],
            non_manifold_edges=int((counts > 2).sum()),
            non_manifold_vertices=topo["non_two_manifold_vertices"],
            connected_components=topo["connected_components_number"],
            holes=topo["number_holes"],
            zero_area_faces=int((_face_areas(v, f) <= 1e-14 * diag**2).sum()),
            duplicate_faces=int(len(f) - len(np.unique(np.sort(f, axis=1), axis=0))),
            is_watertight=bool(len(counts) and (counts == 2).all()),
            is_oriented=bool((dcounts == 1).all()),
            signed_volume=float(_signed_volumes(v, f, np.zeros(len(f), dtype=np.int64), 1)[0]),
        )


@dataclass
class StepRecord:
    """One cleaning step and its net effect on the counts."""

    step: str
    vertices_before: int
    vertices_after: int
    faces_before: int
    faces_after: int
    note: str = ""

    @property
    def vertices_removed(self) -> int:
        return max(0, self.vertices_before - self.vertices_after)

    @property
    def vertices_added(self) -> int:
        return max(0, self.vertices_after - self.vertices_before)

    @property
    def faces_removed(self) -> int:
        return max(0, self.faces_before - self.faces_after)

    @property
    def faces_added(self) -> int:
        return max(0, self.faces_after - self.faces_before)


@dataclass
class CleanReport:
    """Before/after topology and what each step did, for logs and the CLI."""

    before: MeshStats
    after: MeshStats
    steps: list[StepRecord] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        steps = [
            {**asdict(s), "vertices_removed": s.vertices_removed, "vertices_added": s.vertices_added,
             "faces_removed": s.faces_removed, "faces_added": s.faces_added}
            for s in self.steps
        ]
        return {"before": asdict(self.before), "after": asdict(self.after), "steps": steps}

    def to_text(self) -> str:
        b, a = asdict(self.before), asdict(self.after)
        lines = [f"{'':24}{'before':>12}{'after':>12}"]
        for k in b:
            fmt = (lambda x: f"{x:.6g}") if k == "signed_volume" else str
            lines.append(f"{k:24}{fmt(b[k]):>12}{fmt(a[k]):>12}")
        lines.append("steps:")
        for s in self.steps:
            dv, df = s.vertices_after - s.vertices_before, s.faces_after - s.faces_before
            note = f"  ({s.note})" if s.note else ""
            lines.append(f"  {s.step:30} vertices {dv:+7d}  faces {df:+7d}{note}")
        return "\n".join(lines)


# ==================================================================== transfer


@dataclass
class BarycentricMap:
    """Each input vertex as a point on the cleaned surface.

    Input vertex i sits at ``sum_k weights[i, k] * cleaned.vertices[indices[i, k]]``
    (exactly, with a one-hot weight, where the vertex survived or was merged into
    a survivor; otherwise its closest point, `distance` away).
    """

    face: np.ndarray  # (V_in,) int64, cleaned face index
    indices: np.ndarray  # (V_in, 3) int64, = cleaned.faces[face]
    weights: np.ndarray  # (V_in, 3) float64 barycentric coordinates, rows sum to 1
    distance: np.ndarray  # (V_in,) input vertex to its point on the cleaned surface
    exact: np.ndarray  # (V_in,) bool, maps onto a cleaned vertex at its own position
    num_cleaned: int

    def transfer(self, values: Any) -> Any:
        """(Vc, ...) values on the cleaned vertices -> (V_in, ...) on the input's.
        numpy arrays or torch tensors (differentiable, on the tensor's device)."""
        if type(values).__module__.startswith("torch"):
            import torch

            idx = torch.as_tensor(self.indices, device=values.device)
            w = torch.as_tensor(self.weights, dtype=values.dtype, device=values.device)
        else:
            values, idx, w = np.asarray(values), self.indices, self.weights
        if values.shape[0] != self.num_cleaned:
            raise ValueError(f"expected {self.num_cleaned} rows (cleaned vertices), got {values.shape[0]}")
        w = w.reshape(w.shape + (1,) * (values.ndim - 1))
        return (values[idx] * w).sum(1)

    def to_sparse(self) -> csr_matrix:
        """The (V_in, Vc) matrix W with input_values = W @ cleaned_values."""
        n = self.indices.shape[0]
        rows = np.repeat(np.arange(n), 3)
        return coo_matrix((self.weights.ravel(), (rows, self.indices.ravel())), shape=(n, self.num_cleaned)).tocsr()


@dataclass
class CleanResult:
    """The cleaned mesh, what happened, and the maps between it and the input."""

    mesh: TriMesh
    report: CleanReport
    cleaned_to_input: np.ndarray  # (Vc,) int64, input vertex at the same position, -1 if new
    input_to_cleaned: BarycentricMap

    def transfer_to_input(self, values_on_cleaned: Any) -> Any:
        """Per-vertex data on the cleaned mesh -> every input vertex, input order."""
        return self.input_to_cleaned.transfer(values_on_cleaned)


# ======================================================================== main


def topology(mesh: TriMesh) -> dict[str, Any]:
    """pymeshlab's `get_topological_measures` as plain Python values: boundary_edges,
    non_two_manifold_edges, non_two_manifold_vertices, connected_components_number,
    is_mesh_two_manifold, number_holes (-1 if not two-manifold), genus, ..."""
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=mesh.vertices, face_matrix=mesh.faces.astype(np.int32)))
    return {k: (v if isinstance(v, bool) else int(v)) for k, v in ms.get_topological_measures().items()}


def clean_mesh(mesh: TriMesh, options: CleanOptions | None = None) -> CleanResult:
    """Repair `mesh` (see the module docstring for the steps) and map it back.

    Raises MeshError for arrays that are not a mesh at all (no faces, NaN, bad
    indices) or when cleaning leaves no faces.
    """
    opt = options or CleanOptions()
    validate_mesh(mesh)
    diag = _diagonal(mesh.vertices)
    w = _Work(mesh.vertices, mesh.faces, np.arange(mesh.num_vertices, dtype=np.float64))
    steps: list[StepRecord] = []

    def step(name: str, fn: Callable[[_Work], tuple[_Work, str]]) -> None:
        nonlocal w
        new, note = fn(w)
        steps.append(StepRecord(name, len(w.v), len(new.v), len(w.f), len(new.f), note))
        w = new

    if opt.merge_threshold > 0:
        pct = pymeshlab.PercentageValue(100.0 * opt.merge_threshold)
        step("merge close vertices", _filter("meshing_merge_close_vertices", threshold=pct))
    else:
        step("merge identical vertices", _filter("meshing_remove_duplicate_vertices"))
    step("remove duplicate faces", _filter("meshing_remove_duplicate_faces"))
    step("remove zero-area faces", _filter("meshing_remove_null_faces"))
    step("remove unreferenced vertices", _filter("meshing_remove_unreferenced_vertices"))
    if opt.repair_nonmanifold:
        step("drop dangling fins", _drop_dangling_fins)
        for _ in range(3):  # removing faces can expose new non-manifold vertices
            step("repair non-manifold edges", _filter("meshing_repair_non_manifold_edges", method="Remove Faces"))
            step("repair non-manifold vertices", _filter("meshing_repair_non_manifold_vertices", vertdispratio=0.0))
            step("remove unreferenced vertices", _filter("meshing_remove_unreferenced_vertices"))
            _, counts = np.unique(_undirected_edges(w.f), axis=0, return_counts=True)
            if (counts <= 2).all() and topology(w.mesh())["non_two_manifold_vertices"] == 0:
                break  # (pymeshlab's own non-manifold *edge* count is unstable, see MeshStats)
    if opt.keep_largest_component:
        step("keep largest component", _keep_largest)
    if opt.close_holes_max_edges > 0:
        # Every parameter explicit: pymeshlab carries filter state between calls (see mesh/meshlab.py).
        step("close holes", _filter("meshing_close_holes", maxholesize=int(opt.close_holes_max_edges), selected=False,
                                    newfaceselected=False, selfintersection=True, refinehole=False,
                                    refineholeedgelen=pymeshlab.PercentageValue(3.0)))
        # pymeshlab leaves holes it cannot triangulate without degenerate faces
        # (e.g. a hole pinched at a vertex that the non-manifold repair split).
        step("fan-fill remaining holes", lambda x: _fan_fill_holes(x, int(opt.close_holes_max_edges)))
    if opt.orient:
        step("orient coherently", _filter("meshing_re_orient_faces_coherently"))
        step("orient outward", _orient_outward)
    if opt.remesh:
        step("isotropic remeshing", lambda x: _remesh(x, opt.target_faces))
    elif opt.target_faces is not None:
        step("quadric decimation", lambda x: _decimate(x, int(opt.target_faces), opt.optimal_placement))
    if opt.remesh or opt.target_faces is not None:
        step("remove zero-area faces", _filter("meshing_remove_null_faces"))
        step("remove unreferenced vertices", _filter("meshing_remove_unreferenced_vertices"))
        if opt.orient:
            step("orient outward", _orient_outward)
    if len(w.f) == 0:
        raise MeshError("cleaning removed every face", mesh.name)

    cleaned = TriMesh(w.v, w.f, name=mesh.name)
    c2i = _identity_from_scalar(w.ids, w.v, mesh.vertices, tol=1e-12 * diag)
    i2c = _build_transfer(mesh.vertices, cleaned, c2i, snap=max(opt.merge_threshold, 1e-12) * diag)
    report = CleanReport(before=MeshStats.of(mesh), after=MeshStats.of(cleaned), steps=steps)
    return CleanResult(mesh=cleaned, report=report, cleaned_to_input=c2i, input_to_cleaned=i2c)


# ====================================================================== steps


@dataclass
class _Work:
    """The mesh between steps; `ids` is the input index carried as vertex scalar."""

    v: np.ndarray
    f: np.ndarray
    ids: np.ndarray

    def meshset(self) -> pymeshlab.MeshSet:
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=self.v, face_matrix=self.f.astype(np.int32),
                                   v_scalar_array=self.ids))
        return ms

    @classmethod
    def of(cls, ms: pymeshlab.MeshSet) -> _Work:
        m = ms.current_mesh()
        v = m.vertex_matrix().astype(np.float64).reshape(-1, 3)
        f = m.face_matrix().astype(np.int64).reshape(-1, 3)
        # a filter that dropped the scalar leaves no identity: every vertex then counts as new
        ids = m.vertex_scalar_array().astype(np.float64) if m.has_vertex_scalar() else np.full(len(v), np.nan)
        return cls(v, f, ids)

    def mesh(self) -> TriMesh:
        return TriMesh(self.v, self.f)

    def with_faces(self, f: np.ndarray) -> _Work:
        return _Work(self.v, np.ascontiguousarray(f, dtype=np.int64).reshape(-1, 3), self.ids)


def _filter(name: str, **params: Any) -> Callable[[_Work], tuple[_Work, str]]:
    """A step running one pymeshlab filter. A filter that refuses the mesh
    (e.g. hole closing on a non-manifold one) is skipped, with its reason noted,
    rather than failing the whole clean."""

    def run(w: _Work) -> tuple[_Work, str]:
        if len(w.f) == 0:
            return w, "skipped: no faces"
        ms = w.meshset()
        try:
            getattr(ms, name)(**params)
        except pymeshlab.PyMeshLabException as e:
            return w, "skipped: " + " ".join(str(e).split())
        return _Work.of(ms), ""

    return run


def _boundary_loops(f: np.ndarray) -> list[list[int]]:
    """Closed loops of boundary edges (edges of exactly one face), as vertex lists.

    Walked without regard to winding (which may still be incoherent here);
    a vertex where two loops touch is simply visited twice.
    """
    half = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    keys, counts = np.unique(np.sort(half, axis=1), axis=0, return_counts=True)
    unused: dict[int, list[int]] = {}
    for (a, b), c in zip(keys.tolist(), counts.tolist()):
        if c == 1:
            unused.setdefault(a, []).append(b)
            unused.setdefault(b, []).append(a)
    loops = []
    while unused:
        start = next(iter(unused))
        loop, cur = [start], start
        while True:
            nxt = unused[cur].pop()
            unused[nxt].remove(cur)
            for vertex in (cur, nxt):
                if not unused[vertex]:
                    del unused[vertex]
            if nxt == start:
                break
            loop.append(nxt)
            cur = nxt
            if cur not in unused:  # an open chain (should not happen on a mesh)
                loop = []
                break
        if len(loop) >= 3:
            loops.append(loop)
    return loops


def _fan_fill_holes(w: _Work, max_edges: int) -> tuple[_Work, str]:
    """Close each boundary loop of at most `max_edges` edges with a fan around a
    new vertex at its centroid, each new face wound against its neighbour."""
    loops = [loop for loop in _boundary_loops(w.f) if len(loop) <= max_edges]
    if not loops:
        return w, ""
    half = {(int(a), int(b)) for a, b in np.concatenate([w.f[:, [0, 1]], w.f[:, [1, 2]], w.f[:, [2, 0]]])}
    v, ids, faces = [w.v], [w.ids], [w.f]
    centre = len(w.v)
    for loop in loops:
        v.append(w.v[loop].mean(0, keepdims=True))
        ids.append(np.array([np.nan]))  # a new vertex: no input identity
        for i in range(len(loop)):
            a, b = loop[i], loop[(i + 1) % len(loop)]
            faces.append(np.array([[b, a, centre]] if (a, b) in half else [[a, b, centre]]))
        centre += 1
    return _Work(np.concatenate(v), np.concatenate(faces).astype(np.int64), np.concatenate(ids)), f"filled {len(loops)} hole(s)"


def _drop_dangling_fins(w: _Work) -> tuple[_Work, str]:
    """On each edge with k > 2 faces, drop up to k - 2 of the faces that have an
    open (boundary) edge: a fin glued onto a closed surface. pymeshlab's own
    repair removes the *smallest* faces instead, which can punch a hole next to
    a large fin and leave the fin as a flap."""
    f = w.f
    if len(f) == 0:
        return w, ""
    _, inv, cnt = np.unique(_undirected_edges(f), axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    edge_faces = np.tile(np.arange(len(f)), 3)  # row r of _undirected_edges belongs to face r % F
    open_edges = np.bincount(edge_faces, weights=(cnt[inv] == 1), minlength=len(f))
    sel = np.nonzero(cnt[inv] > 2)[0]
    if sel.size == 0:
        return w, ""
    e, fc = inv[sel], edge_faces[sel]
    order = np.lexsort((open_edges[fc], e))  # per edge, the least open faces first
    e, fc = e[order], fc[order]
    start = np.searchsorted(e, e)  # first row of each edge's group
    rank = np.arange(e.size) - start
    drop = np.unique(fc[(rank >= 2) & (open_edges[fc] > 0)])
    keep = np.ones(len(f), dtype=bool)
    keep[drop] = False
    return w.with_faces(f[keep]), f"{drop.size} fin face(s)" if drop.size else ""


def _keep_largest(w: _Work) -> tuple[_Work, str]:
    labels, n = _face_components(w.v.shape[0], w.f)
    if n <= 1:
        return w, ""
    sizes = np.bincount(labels, minlength=n)
    kept = w.with_faces(w.f[labels == np.argmax(sizes)])
    return _filter("meshing_remove_unreferenced_vertices")(kept)[0], f"dropped {n - 1} component(s)"


def _orient_outward(w: _Work) -> tuple[_Work, str]:
    """Flip every component whose signed volume (about its own centroid) is
    negative: coherent winding alone may be coherently inside-out."""
    labels, n = _face_components(w.v.shape[0], w.f)
    vol = _signed_volumes(w.v, w.f, labels, n)
    flip = vol[labels] < 0
    if not flip.any():
        return w, ""
    f = w.f.copy()
    f[flip] = f[flip][:, [0, 2, 1]]
    return w.with_faces(f), f"flipped {int((vol < 0).sum())} of {n} component(s)"


def _decimate(w: _Work, target: int, optimal_placement: bool = True) -> tuple[_Work, str]:
    if target >= len(w.f):
        return w, f"skipped: already {len(w.f)} <= {target} faces"
    ms = w.meshset()
    decimate(ms, targetfacenum=max(int(target), 4), preservetopology=True, preserveboundary=True,
             optimalplacement=bool(optimal_placement), planarquadric=True, autoclean=True)
    return _Work.of(ms), ""


def _remesh(w: _Work, target_faces: int | None) -> tuple[_Work, str]:
    """Edge length from the target face count (equilateral triangles tile the
    area: A = N * sqrt(3)/4 * L^2), else the current mean edge length."""
    if target_faces:
        length = float(np.sqrt(4.0 * _face_areas(w.v, w.f).sum() / (np.sqrt(3.0) * target_faces)))
    else:
        e = _undirected_edges(w.f)
        length = float(np.linalg.norm(w.v[e[:, 0]] - w.v[e[:, 1]], axis=1).mean())
    ms = w.meshset()
    isotropic_remesh(ms, length)
    return _Work.of(ms), f"target edge length {length:.4g}"


# ==================================================================== mapping


def _identity_from_scalar(ids: np.ndarray, v_clean: np.ndarray, v_in: np.ndarray, tol: float) -> np.ndarray:
    """Input index per cleaned vertex: its carried scalar, trusted only if it is
    an integer naming an input vertex at the same position (interpolated
    scalars of new vertices fail this). -1 otherwise."""
    out = np.full(len(v_clean), -1, dtype=np.int64)
    r = np.rint(ids)
    ok = np.isfinite(ids) & (np.abs(ids - r) < 1e-6) & (r >= 0) & (r < len(v_in))
    cand = r[ok].astype(np.int64)
    same = np.linalg.norm(v_in[cand] - v_clean[ok], axis=1) <= tol
    out[np.nonzero(ok)[0][same]] = cand[same]
    return out


def _build_transfer(v_in: np.ndarray, cleaned: TriMesh, c2i: np.ndarray, snap: float) -> BarycentricMap:
    """Survivors map to themselves, merged duplicates (within `snap`) to their
    survivor, everything else to its closest point on the cleaned surface."""
    vc, fc = cleaned.vertices, cleaned.faces
    n = len(v_in)
    corner = np.full(len(vc), -1, dtype=np.int64)
    corner[fc.ravel()] = np.arange(fc.size)  # one corner (face*3 + slot) per used vertex

    target = np.full(n, -1, dtype=np.int64)  # cleaned vertex for exact matches
    surv = np.nonzero(c2i >= 0)[0]
    first_in, first_pos = np.unique(c2i[surv], return_index=True)
    target[first_in] = surv[first_pos]
    rest = np.nonzero(target < 0)[0]
    if rest.size:
        d, j = cKDTree(vc).query(v_in[rest])
        near = d <= snap
        target[rest[near]] = j[near]
    target[(target >= 0) & (corner[np.maximum(target, 0)] < 0)] = -1  # unreferenced: no face to stand on

    face = np.zeros(n, dtype=np.int64)
    bary = np.zeros((n, 3))
    exact = target >= 0
    face[exact] = corner[target[exact]] // 3
    bary[np.nonzero(exact)[0], corner[target[exact]] % 3] = 1.0
    far = np.nonzero(~exact)[0]
    if far.size:
        face[far], bary[far] = closest_points_on_mesh(v_in[far], vc, fc)
    idx = fc[face]
    dist = np.linalg.norm(np.einsum("nk,nkd->nd", bary, vc[idx]) - v_in, axis=1)
    return BarycentricMap(face, idx, bary, dist, exact, len(vc))


def closest_points_on_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                           chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """Exact closest point on a triangle mesh, as (face (N,), barycentric (N, 3)).

    trimesh.proximity needs rtree, which is not installed; this uses a KD-tree
    of face centroids: the k nearest give an upper bound d on the distance, then
    every face whose bounding sphere comes within d is tested exactly.
    """
    import trimesh

    tri = vertices[faces]
    cen = tri.mean(1)
    rad = np.linalg.norm(tri - cen[:, None], axis=2).max(1)
    tree = cKDTree(cen)
    k = min(8, len(faces))
    out_f = np.empty(len(points), dtype=np.int64)
    out_b = np.empty((len(points), 3))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk]
        _, cand = tree.query(p, k=k)
        cand = cand.reshape(len(p), k)
        pi = np.repeat(np.arange(len(p)), k)
        ub = _pair_dist(tri, p, pi, cand.ravel()).reshape(len(p), k).min(1)
        lists = tree.query_ball_point(p, ub + rad.max() + 1e-12)
        pi = np.repeat(np.arange(len(p)), [len(x) for x in lists])
        fi = np.fromiter((j for x in lists for j in x), dtype=np.int64, count=pi.size)
        keep = np.linalg.norm(p[pi] - cen[fi], axis=1) - rad[fi] <= ub[pi] + 1e-12
        pi, fi = pi[keep], fi[keep]
        d = _pair_dist(tri, p, pi, fi)
        order = np.lexsort((d, pi))
        _, first = np.unique(pi[order], return_index=True)
        best = fi[order][first]
        q = trimesh.triangles.closest_point(tri[best], p)
        b = trimesh.triangles.points_to_barycentric(tri[best], q)
        b = np.clip(np.nan_to_num(b, nan=1.0 / 3.0), 0.0, None)
        out_f[s:s + len(p)] = best
        out_b[s:s + len(p)] = b / b.sum(1, keepdims=True)
    return out_f, out_b


# ===================================================================== helpers


def _pair_dist(tri: np.ndarray, p: np.ndarray, pi: np.ndarray, fi: np.ndarray) -> np.ndarray:
    import trimesh

    return np.linalg.norm(trimesh.triangles.closest_point(tri[fi], p[pi]) - p[pi], axis=1)


def _undirected_edges(f: np.ndarray) -> np.ndarray:
    """(3F, 2) sorted edges; row r belongs to face r % F."""
    return np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)


def _face_components(num_vertices: int, f: np.ndarray) -> tuple[np.ndarray, int]:
    """Connected components (through shared vertices) as a label per face."""
    e = _undirected_edges(f)
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(num_vertices, num_vertices))
    n, vlabel = connected_components(g, directed=False)
    flabel = vlabel[f[:, 0]]
    uniq, flabel = np.unique(flabel, return_inverse=True)  # only components that have faces
    return flabel.reshape(-1), len(uniq)


def _signed_volumes(v: np.ndarray, f: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """Signed volume per component, about the component's centroid (so that an
    open component's sign does not depend on where the origin is)."""
    tri = v[f]
    cen = np.zeros((n, 3))
    np.add.at(cen, labels, tri.mean(1))
    cen /= np.maximum(np.bincount(labels, minlength=n), 1)[:, None]
    t = tri - cen[labels][:, None]
    vol = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])) / 6.0
    return np.bincount(labels, weights=vol, minlength=n)


def _face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    tri = v[f]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def _diagonal(v: np.ndarray) -> float:
    return float(np.linalg.norm(v.max(0) - v.min(0))) if len(v) else 0.0
