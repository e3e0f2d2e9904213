"""`ponymitsuba export`: the .glb loads (pygltflib, trimesh), and an independent glTF skinning (numpy, written
here from the glTF 2.0 spec) re-poses it like the project's own `rig.skinning.pose`."""

import json
import math

import numpy as np
import pygltflib
import pytest
import torch

from ponymitsuba.errors import InputError
from ponymitsuba.io.gltf import MotionClip, SkinnedMesh, glb_bytes, limit_influences

#: the documented bounds (docs/export.md) of the 4-influence truncation on the built-in animal ("public" weights,
#: the default of stage 1, fit and generate --mesh), gait library motions: vertex error / mesh size (longest
#: bounding-box side), the largest and the mean over vertices and frames. Measured: max 0.045 (eat), mean <= 0.003.
TRUNCATION_BOUND = 0.05
TRUNCATION_MEAN_BOUND = 0.005


# --------------------------------------------------------------------------- an independent glTF reader and skinner


def _accessor(gltf: pygltflib.GLTF2, blob: bytes, index: int) -> np.ndarray:
    acc = gltf.accessors[index]
    view = gltf.bufferViews[acc.bufferView]
    dtype = {5126: np.float32, 5125: np.uint32, 5123: np.uint16, 5121: np.uint8}[acc.componentType]
    width = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}[acc.type]
    start = (view.byteOffset or 0) + (acc.byteOffset or 0)
    assert view.byteStride in (None, 0, width * np.dtype(dtype).itemsize)
    data = np.frombuffer(blob, dtype=dtype, count=acc.count * width, offset=start)
    return data.reshape(acc.count, width) if width > 1 else data.copy()


def _quat_matrix(q):
    x, y, z, w = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _slerp(a, b, u):
    dot = float(np.dot(a, b))
    if dot < 0:
        b, dot = -b, -dot
    if dot > 0.9995:
        q = a + u * (b - a)
        return q / np.linalg.norm(q)
    theta = math.acos(dot)
    return (math.sin((1 - u) * theta) * a + math.sin(u * theta) * b) / math.sin(theta)


def _sample(times, values, t, path):
    if t <= times[0]:
        return values[0]
    if t >= times[-1]:
        return values[-1]
    k = int(np.searchsorted(times, t, side="right")) - 1
    u = (t - times[k]) / (times[k + 1] - times[k])
    if path == "rotation":
        return _slerp(values[k].astype(np.float64), values[k + 1].astype(np.float64), u)
    return (1 - u) * values[k] + u * values[k + 1]


def skin_glb(data: bytes, animation: int, t: float) -> tuple[np.ndarray, dict]:
    """Posed vertices [V, 3] of the .glb's skinned mesh at time t of an animation (glTF 2.0, section 3.7.3)."""
    gltf = pygltflib.GLTF2.load_from_bytes(data)
    blob = gltf.binary_blob()
    trs = {}
    for i, node in enumerate(gltf.nodes):
        assert node.matrix is None or node.matrix == [1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]
        trs[i] = {"translation": np.array(node.translation or [0, 0, 0], float),
                  "rotation": np.array(node.rotation or [0, 0, 0, 1], float), "scale": np.array(node.scale or [1, 1, 1], float)}
    anim = gltf.animations[animation]
    for ch in anim.channels:
        sampler = anim.samplers[ch.sampler]
        assert sampler.interpolation == "LINEAR"
        times = _accessor(gltf, blob, sampler.input).astype(np.float64)
        values = _accessor(gltf, blob, sampler.output).astype(np.float64)
        trs[ch.target.node][ch.target.path] = _sample(times, values, t, ch.target.path)
    parent = {c: i for i, n in enumerate(gltf.nodes) for c in (n.children or [])}
    world = {}

    def world_of(i):
        if i not in world:
            m = np.eye(4)
            m[:3, :3] = _quat_matrix(trs[i]["rotation"]) * trs[i]["scale"][None, :]
            m[:3, 3] = trs[i]["translation"]
            world[i] = m if i not in parent else world_of(parent[i]) @ m
        return world[i]

    skin = gltf.skins[0]
    ibm = _accessor(gltf, blob, skin.inverseBindMatrices).reshape(-1, 4, 4).transpose(0, 2, 1)  # column-major
    joint_mats = np.stack([world_of(j) @ ibm[k] for k, j in enumerate(skin.joints)])
    prim = gltf.meshes[0].primitives[0]
    pos = _accessor(gltf, blob, prim.attributes.POSITION).astype(np.float64)
    joints = _accessor(gltf, blob, prim.attributes.JOINTS_0).astype(np.int64)
    weights = _accessor(gltf, blob, prim.attributes.WEIGHTS_0).astype(np.float64)
    skin_m = (weights[:, :, None, None] * joint_mats[joints]).sum(1)  # [V, 4, 4]
    posed = (skin_m[:, :3, :3] @ pos[:, :, None])[:, :, 0] + skin_m[:, :3, 3]
    return posed, {"gltf": gltf, "blob": blob, "joints": joints, "weights": weights, "positions": pos}


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def animal():
    from ponymitsuba.instance import builtin_instance

    return builtin_instance(seed=0, skinning="public")


def _motion(skeleton, frames: int = 3, seed: int = 0):
    from ponymitsuba.demo import stride_pose

    g = np.random.default_rng(seed)
    stride = stride_pose(skeleton).double().numpy()
    angles = np.stack([stride * math.cos(2 * math.pi * t / frames) for t in range(frames)]) + g.normal(0, 0.15, (frames, 20, 3))
    root_aa = g.normal(0, 0.4, (frames, 3))
    root_t = g.normal(0, 0.3, (frames, 3))
    return angles, root_aa, root_t


def _project_pose(rest, skeleton, weights, angles, root_aa, root_t, joints=None):
    from ponymitsuba.rig.skinning import pose

    j = None if joints is None else torch.as_tensor(joints, dtype=torch.float64)
    return pose(torch.as_tensor(rest, dtype=torch.float64), skeleton, torch.as_tensor(angles), torch.as_tensor(root_aa),
                torch.as_tensor(root_t), weights=torch.as_tensor(weights, dtype=torch.float64), joints=j, root_format="axis_angle").numpy()


def _four_sparse(weights: np.ndarray) -> np.ndarray:
    index, w = limit_influences(weights, 4)
    out = np.zeros_like(weights, dtype=np.float64)
    np.put_along_axis(out, index, w, axis=1)
    return out


# --------------------------------------------------------------------------- tests


def test_glb_loads_with_skin_animation_and_consistent_counts(animal, tmp_path):
    import trimesh

    from ponymitsuba.io.gltf import write_glb

    angles, root_aa, root_t = _motion(animal.skeleton, 3)
    mesh = SkinnedMesh(animal.mesh.vertices, animal.mesh.faces, animal.skeleton, animal.weights.double().numpy(), name="builtin:0")
    path = write_glb(tmp_path / "a.glb", mesh, [MotionClip("m0", angles, root_aa, root_t, 10.0), MotionClip("m1", angles[:2], None, None, 5.0)])
    assert not list(tmp_path.glob(".*"))  # no temporary left behind (atomic write)
    data = path.read_bytes()
    _, parts = skin_glb(data, 0, 0.0)
    gltf, blob = parts["gltf"], parts["blob"]
    v = animal.mesh.num_vertices
    prim = gltf.meshes[0].primitives[0]
    for name in ("POSITION", "NORMAL", "COLOR_0", "JOINTS_0", "WEIGHTS_0"):
        assert gltf.accessors[getattr(prim.attributes, name)].count == v, name
    assert gltf.accessors[prim.indices].count == 3 * animal.mesh.num_faces
    assert np.abs(parts["weights"].sum(1) - 1.0).max() < 1e-6
    assert (parts["weights"] >= 0).all()
    skin = gltf.skins[0]
    assert len(skin.joints) == 21 == gltf.accessors[skin.inverseBindMatrices].count
    assert parts["joints"].max() < len(skin.joints)
    assert [a.name for a in gltf.animations] == ["m0", "m1"]
    for anim, frames in zip(gltf.animations, (3, 2)):
        assert len(anim.channels) == 22  # 20 bone rotations + root translation and rotation
        for s in anim.samplers:
            assert gltf.accessors[s.input].count == gltf.accessors[s.output].count == frames
        assert {(c.target.node, c.target.path) for c in anim.channels} >= {(1, "translation"), (1, "rotation")}
    normals = _accessor(gltf, blob, prim.attributes.NORMAL)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-5)
    # the bone nodes follow the rig's hierarchy
    names = [n.name for n in gltf.nodes]
    for b in range(20):
        p = int(animal.skeleton.parents[b])
        holder = names.index("root") if p < 0 else names.index(animal.skeleton.names[p])
        assert 2 + b in gltf.nodes[holder].children
    scene = trimesh.load(path, process=False)
    geometry = list(scene.geometry.values())
    assert len(geometry) == 1 and geometry[0].vertices.shape == (v, 3) and len(geometry[0].faces) == animal.mesh.num_faces


def test_independent_glTF_skinning_matches_the_project_pose(animal):
    """With weights that fit in 4 influences, the .glb re-posed from its animation equals `rig.skinning.pose`."""
    weights = _four_sparse(animal.weights.double().numpy())
    angles, root_aa, root_t = _motion(animal.skeleton, 4, seed=1)
    rest = animal.mesh.vertices
    size = float((rest.max(0) - rest.min(0)).max())
    data = glb_bytes(SkinnedMesh(rest, animal.mesh.faces, animal.skeleton, weights), [MotionClip("m", angles, root_aa, root_t, 8.0)])
    expected = _project_pose(rest, animal.skeleton, weights, angles, root_aa, root_t)
    for t in range(4):
        posed, _ = skin_glb(data, 0, t / 8.0)
        err = np.abs(posed - expected[t]).max() / size
        assert err < 1e-4, (t, err)
    # between keys the glTF pose is in between (slerp), not the project's: only a sanity check of continuity
    mid, _ = skin_glb(data, 0, 0.5 / 8.0)
    assert np.abs(mid - 0.5 * (expected[0] + expected[1])).max() / size < 0.2


def test_refined_rig_joints_are_the_bind_pose(animal):
    """Another set of rest joints (a fit's refined rig) is what the skin binds to."""
    weights = _four_sparse(animal.weights.double().numpy())
    joints = animal.skeleton.joints.double().numpy() + np.random.default_rng(3).normal(0, 0.03, (21, 3))
    angles, root_aa, root_t = _motion(animal.skeleton, 2, seed=2)
    rest = animal.mesh.vertices * np.array([1.1, 0.9, 1.0])
    data = glb_bytes(SkinnedMesh(rest, animal.mesh.faces, animal.skeleton, weights, joints), [MotionClip("m", angles, root_aa, root_t)])
    expected = _project_pose(rest, animal.skeleton, weights, angles, root_aa, root_t, joints)
    posed, parts = skin_glb(data, 0, 0.1)
    assert np.abs(posed - expected[1]).max() < 1e-4 * 2.0
    assert np.abs(parts["positions"] - rest).max() < 1e-6


def test_four_influence_truncation_error_on_the_builtin_animal(animal):
    """The top-4 truncation against the full weights, on the gait library (documented in docs/export.md)."""
    from ponymitsuba.data.gaits import GAITS, GaitParams, generate_motion

    rest = animal.mesh.vertices
    size = float((rest.max(0) - rest.min(0)).max())
    full = animal.weights.double().numpy()
    four = _four_sparse(full)
    index, _ = limit_influences(full, 4)
    kept = np.take_along_axis(full, index, 1).sum(1)
    index8, w8 = limit_influences(full, 8)
    eight = np.zeros_like(full)
    np.put_along_axis(eight, index8, w8, axis=1)
    errors, means, errors8 = [], [], []
    for gait in GAITS:
        motion = generate_motion(GaitParams(gait), 6, animal.skeleton)
        angles = motion.rotations.double().numpy()
        zero = np.zeros((len(angles), 3))
        a = _project_pose(rest, animal.skeleton, full, angles, zero, zero)
        e = np.linalg.norm(a - _project_pose(rest, animal.skeleton, four, angles, zero, zero), axis=-1) / size
        errors.append(e.max())
        means.append(e.mean())
        errors8.append(np.linalg.norm(a - _project_pose(rest, animal.skeleton, eight, angles, zero, zero), axis=-1).max() / size)
    print(f"4-influence truncation: weight mass kept min {kept.min():.3f} mean {kept.mean():.3f}; max vertex error / size per "
          f"gait {dict(zip(GAITS, np.round(errors, 4).tolist()))}, mean {dict(zip(GAITS, np.round(means, 5).tolist()))}; "
          f"8 influences: max {max(errors8):.4f}")
    assert 0.0 < max(errors) < TRUNCATION_BOUND
    assert max(means) < TRUNCATION_MEAN_BOUND
    assert max(errors8) < 0.1 * max(errors)


def test_bad_inputs_name_the_file_and_the_problem(animal, tmp_path, capsys):
    from ponymitsuba.train.export import export_glb

    mesh = SkinnedMesh(animal.mesh.vertices, animal.mesh.faces, animal.skeleton, animal.weights.double().numpy()[:-5], name="horse.obj")
    with pytest.raises(InputError, match=r"horse\.obj: vertex-count mismatch"):
        glb_bytes(mesh, [])
    good = SkinnedMesh(animal.mesh.vertices, animal.mesh.faces, animal.skeleton, animal.weights.double().numpy(), name="horse.obj")
    angles = np.zeros((2, 20, 3))
    angles[1, 3, 0] = np.nan
    with pytest.raises(InputError, match="m.json.*frame 1: bone rotations hold NaN"):
        glb_bytes(good, [MotionClip("walk", angles, source="m.json")])
    with pytest.raises(InputError, match="no such file"):
        export_glb(tmp_path / "missing.json", tmp_path / "a.glb")
    doc = {"schema": "ponymitsuba motions v1", "subject": {"kind": "mesh", "source": "builtin:0"},
           "motions": [{"name": "m", "frames": [{"bone_rotations": [[0.0, float("nan"), 0.0]] * 20}]}]}
    (tmp_path / "nan.json").write_text(json.dumps(doc))
    with pytest.raises(InputError, match=r"nan\.json: motion 0 frame 0: bone_rotations holds NaN"):
        export_glb(tmp_path / "nan.json", tmp_path / "a.glb")
    with pytest.raises(InputError, match=r"\.glb"):
        export_glb(tmp_path / "nan.json", tmp_path / "a.gltf")
    assert not (tmp_path / "a.glb").exists()
    from ponymitsuba.cli import main

    assert main(["export", str(tmp_path / "nan.json"), "--out", str(tmp_path / "a.glb")]) == 2
    assert "nan.json: motion 0 frame 0: bone_rotations holds NaN" in capsys.readouterr().err
    assert main(["export", "--mesh", str(tmp_path / "none.obj"), "--motion", str(tmp_path / "nan.json"), "--out", str(tmp_path / "a.glb")]) == 2
    assert "none.obj: no such mesh file" in capsys.readouterr().err


def test_cli_exports_a_user_mesh_in_its_vertex_order(animal, tmp_path):
    """`export --mesh MESH --motion MOTION`: the user's vertex order and colours, posed as `Instance.pose_input` poses it."""
    import trimesh

    from ponymitsuba.cli import main
    from ponymitsuba.data.gaits import GaitParams, generate_motion, save_motion
    from ponymitsuba.instance import prepare_instance

    # the built-in animal as a user's file: another frame (z up, scaled) and a shuffled vertex order
    g = np.random.default_rng(0)
    perm = g.permutation(animal.mesh.num_vertices)
    inverse = np.argsort(perm)
    zup = animal.mesh.vertices[perm][:, [0, 2, 1]] * np.array([1.0, -1.0, 1.0]) * 3.0
    user = tmp_path / "animal.ply"  # with vertex colours (sRGB): red, the upper half yellow
    colours = np.zeros((len(zup), 4), np.uint8)
    colours[:, 0] = colours[:, 3] = 255
    colours[zup[:, 2] > 1.0, 1] = 255
    trimesh.Trimesh(zup, inverse[animal.mesh.faces], vertex_colors=colours, process=False).export(user)
    # a long-ish gait file; the GLB must keep its frame count and fps
    motion = generate_motion(GaitParams("trot", fps=12.0), 5, animal.skeleton)
    motion_file = save_motion(tmp_path / "trot.json", motion)
    out = tmp_path / "out" / "user.glb"
    assert main(["export", "--mesh", str(user), "--motion", str(motion_file), "--out", str(out), "--viewer"]) == 0
    assert "user.glb" in (tmp_path / "out" / "viewer.html").read_text()
    data = out.read_bytes()
    instance = prepare_instance(str(user), skinning="public")
    with torch.no_grad():
        expected = instance.pose_input(motion.rotations.double(), motion.root_rotation.double(), motion.root_translation.double()).numpy()
    posed, parts = skin_glb(data, 0, 2 / 12.0)
    assert parts["positions"].shape == (animal.mesh.num_vertices, 3)
    size = float(np.ptp(expected[2], 0).max())
    assert np.abs(posed - expected[2]).max() / size < TRUNCATION_BOUND
    gltf = parts["gltf"]
    assert gltf.accessors[gltf.animations[0].samplers[0].input].max == [pytest.approx(4 / 12.0)]
    # the user's own vertex order: the rest positions are the user's vertices in the SPEC frame
    spec = instance.similarity.apply(zup)
    assert np.abs(parts["positions"] - spec).max() < 1e-5
    colour = _accessor(gltf, parts["blob"], gltf.meshes[0].primitives[0].attributes.COLOR_0)
    assert np.allclose(colour, colours[:, :3] / 255.0)  # the file's colours (0 and 1 are the same in linear RGB)


def test_generated_motions_folder_checks_the_vertex_count(tmp_path):
    """A motions.json of `generate --mesh` whose mesh no longer has the vertices of the posed PLYs is refused."""
    from ponymitsuba.mesh.io import save_mesh
    from ponymitsuba.mesh.procedural import make_quadruped
    from ponymitsuba.mesh.types import TriMesh
    from ponymitsuba.train.export import export_glb

    mesh = make_quadruped(seed=0)
    user = tmp_path / "horse.obj"
    save_mesh(user, mesh)
    frames = [{"bone_rotations": [[0.1, 0.0, 0.0]] * 20, "root": {"axis_angle": [0.0, 1.0, 0.0], "translation": [0.0, 0.0, 0.0]}}] * 2
    doc = {"schema": "ponymitsuba motions v1", "subject": {"kind": "mesh", "source": str(user)},
           "motions": [{"name": "motion_000", "meshes": "meshes/motion_000", "frames": frames}]}
    (tmp_path / "motions.json").write_text(json.dumps(doc))
    save_mesh(tmp_path / "meshes" / "motion_000" / "0000000.ply", TriMesh(mesh.vertices[:-3], mesh.faces[:10]))
    with pytest.raises(InputError, match=r"horse\.obj: vertex-count mismatch.*0000000\.ply\) have"):
        export_glb(tmp_path, tmp_path / "m.glb")
    save_mesh(tmp_path / "meshes" / "motion_000" / "0000000.ply", mesh)
    summary = export_glb(tmp_path, tmp_path / "m.glb")
    assert summary["vertices"] == mesh.num_vertices and summary["frames"] == [2]


def test_fit_folder_rebuilds_the_fitted_rig(tmp_path):
    """A fit's poses.json (refined joints, temperature, proportions): the rebuilt rig poses the input mesh as the
    fit's own `ClipModel.vertices` did for its meshes/*.ply, and `export FIT_DIR` re-poses it within the bound."""
    from dataclasses import asdict

    from ponymitsuba.mesh.io import save_mesh
    from ponymitsuba.mesh.types import TriMesh
    from ponymitsuba.rig.skinning import pose
    from ponymitsuba.train.export import _fit_mesh, export_glb
    from ponymitsuba.train.fit import ClipModel, FitConfig, prepare_fit_instance

    cfg = FitConfig()
    instance, proportions = prepare_fit_instance("builtin:0", cfg)
    model = ClipModel(instance, 3, refine=True, proportions=proportions)
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # a fitted state: moved joints, another temperature, proportions, a pose per frame
        model.rig.joint_offsets.copy_(0.03 * torch.randn(model.rig.joint_offsets.shape, generator=g))
        model.rig.log_temperature.fill_(math.log(0.08))
        model.log_scale.copy_(torch.tensor([0.1, -0.05, 0.02]))
        model.articulation.copy_(4.0 * torch.randn(model.articulation.shape, generator=g))
        model.root_rotation.copy_(0.5 * torch.randn(3, 3, generator=g))
        model.root_translation.copy_(0.3 * torch.randn(3, 3, generator=g))
        rotations = model.rotations()
        weights_input = instance.clean.transfer_to_input(model.rig.weights(instance.rest_vertices))
        rest_input = torch.as_tensor(instance.similarity.apply(instance.input_mesh.vertices), dtype=torch.float32)
        posed_input = model.vertices(rest_input, weights=weights_input, rotations=rotations).double().numpy()
        scale = model.log_scale.exp()
        clip = {"albedo": [0.5, 0.4, 0.3], "scale": scale.tolist(), "skinning_temperature": float(model.rig.temperature()),
                "rest_joints": (model.rig.joints() * scale).tolist()}
    frames = [{"frame": t, "root_pose": {"axis_angle": model.root_rotation[t].tolist(), "translation": model.root_translation[t].tolist()},
               "bone_rotations_euler_xyz": rotations[t].tolist()} for t in range(3)]
    doc = {"config": asdict(cfg), "mesh": instance.input_mesh.name, "clip": clip, "frames": frames}
    fit_dir = tmp_path / "fit"
    fit_dir.mkdir()
    (fit_dir / "poses.json").write_text(json.dumps(doc))
    for t in range(3):
        save_mesh(fit_dir / "meshes" / f"{t:07d}.ply", TriMesh(posed_input[t], instance.input_mesh.faces))

    rebuilt, bend = _fit_mesh(doc, fit_dir / "poses.json")
    assert bend is None and rebuilt.extra_joints == ()  # the built-in animal's tail does not hang: no strand
    again = pose(torch.as_tensor(rebuilt.vertices), instance.skeleton, rotations.double(), model.root_rotation.detach().double(),
                 model.root_translation.detach().double(), weights=torch.as_tensor(rebuilt.weights),
                 joints=torch.as_tensor(rebuilt.joints), root_format="axis_angle").numpy()
    size = float(np.ptp(posed_input[0], 0).max())
    assert np.abs(again - posed_input).max() / size < 1e-5
    summary = export_glb(fit_dir, tmp_path / "fit.glb")
    assert summary["frames"] == [3] and summary["vertices"] == len(posed_input[0])
    posed, _ = skin_glb((tmp_path / "fit.glb").read_bytes(), 0, 0.2)  # frame 2 at the fit's 10 fps
    assert np.abs(posed - posed_input[2]).max() / size < TRUNCATION_BOUND


@pytest.mark.parametrize("log_scale", [(0.0, 0.0, 0.0), (0.06, -0.04, 0.03)], ids=["mesh-proportions", "stretched"])
def test_a_fit_of_a_hanging_tail_exports_its_strand_and_bend(horse_fit_instance, tmp_path, log_scale):
    """The real horse (a hanging tail): its fit binds the tail strand to the tail bone alone and bends it per
    frame (`tail_bend_deg`). The .glb carries both (the bend as a 22nd joint under the tail bone), and the
    independent glTF skinner re-poses the bent tail as the fit's `ClipModel.vertices` posed the input mesh,
    within 1e-5 of the mesh size, at the mesh's proportions and stretched by them (the fit bends before it
    stretches: the joint's turn is made in the unstretched space)."""
    from dataclasses import asdict

    from ponymitsuba.mesh.io import save_mesh
    from ponymitsuba.mesh.types import TriMesh
    from ponymitsuba.rig.tail import hanging_tail_strand
    from ponymitsuba.train.export import export_glb
    from ponymitsuba.train.fit import ClipModel, FitConfig

    mesh_path, instance = horse_fit_instance
    cfg = FitConfig()
    strand = hanging_tail_strand(instance)
    assert strand is not None
    frames = 3
    model = ClipModel(instance, frames, refine=True, proportions=True, tail_strand=strand, tail_bend_deg=cfg.tail_bend_deg)
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        model.rig.joint_offsets.copy_(0.02 * torch.randn(model.rig.joint_offsets.shape, generator=g))
        model.log_scale.copy_(torch.tensor(log_scale))
        model.articulation.copy_(2.0 * torch.randn(model.articulation.shape, generator=g))
        model.root_rotation.copy_(0.4 * torch.randn(frames, 3, generator=g))
        model.root_translation.copy_(0.2 * torch.randn(frames, 3, generator=g))
        model.tail_bend_raw.copy_(torch.tensor([[0.8, 0.3], [-0.6, 0.0], [0.2, -0.9]]))  # up to 60 degrees
        rotations = model.rotations()
        weights_input = instance.clean.transfer_to_input(model.weights(instance.rest_vertices))
        bend_input = instance.clean.transfer_to_input(model.tail_bend.weight[:, None])[:, 0]
        rest_input = torch.as_tensor(instance.similarity.apply(instance.input_mesh.vertices), dtype=torch.float32)
        posed_input = model.vertices(rest_input, weights=weights_input, rotations=rotations, bend_weight=bend_input).double().numpy()
        unbent = model.vertices(rest_input, weights=weights_input, rotations=rotations, bend_weight=torch.zeros_like(bend_input)).double().numpy()
        scale = model.log_scale.exp()
        clip = {"albedo": [0.5, 0.4, 0.3], "scale": scale.tolist(), "skinning_temperature": float(model.rig.temperature()),
                "rest_joints": (model.rig.joints() * scale).tolist()}
        degrees = torch.rad2deg(model.tail_bend_angles())
    records = [{"frame": t, "root_pose": {"axis_angle": model.root_rotation[t].tolist(), "translation": model.root_translation[t].tolist()},
                "bone_rotations_euler_xyz": rotations[t].tolist(), "tail_bend_deg": degrees[t].tolist()} for t in range(frames)]
    fit_dir = tmp_path / "fit"
    fit_dir.mkdir()
    (fit_dir / "poses.json").write_text(json.dumps({"config": asdict(cfg), "mesh": str(mesh_path), "clip": clip, "frames": records}))
    for t in range(frames):
        save_mesh(fit_dir / "meshes" / f"{t:07d}.ply", TriMesh(posed_input[t], instance.input_mesh.faces))

    export_glb(fit_dir, tmp_path / "horse.glb")
    data_glb = (tmp_path / "horse.glb").read_bytes()
    gltf = pygltflib.GLTF2.load_from_bytes(data_glb)
    assert len(gltf.skins[0].joints) == 22 and gltf.nodes[gltf.skins[0].joints[-1]].name == "tail_bend"
    size = float(np.ptp(posed_input[0], 0).max())
    bent = bend_input.numpy() > 0
    moved = np.linalg.norm(posed_input - unbent, axis=-1).max(0)[bent]
    assert moved.max() / size > 0.05  # the bend moves the tail's far part visibly
    for t in range(frames):
        posed, info = skin_glb(data_glb, 0, t / 10.0)
        assert np.abs(posed[bent] - posed_input[t][bent]).max() / size < 1e-5
        assert np.abs(posed - posed_input[t]).max() / size < TRUNCATION_BOUND
    empty = info["weights"] == 0  # the strand's vertices use 1-2 of their 4 slots: the rest name joint 0 (glTF 3.7.3.1)
    assert empty.sum() > bent.sum() and (info["joints"][empty] == 0).all()


def test_generate_output_exports_its_own_posed_meshes(tmp_path):
    """generate's own writer (`write_motions`, a `--mesh` subject): the GLB re-posed at each key matches the PLYs
    it wrote, in the user's vertex order, within the truncation bound."""
    from ponymitsuba.data.gaits import GaitParams, generate_motion
    from ponymitsuba.mesh.io import load_mesh, save_mesh
    from ponymitsuba.mesh.procedural import make_quadruped
    from ponymitsuba.train.export import export_glb
    from ponymitsuba.train.generate import subject_from_mesh, write_motions

    save_mesh(tmp_path / "user.obj", make_quadruped(seed=2))
    subject, instance = subject_from_mesh(tmp_path / "user.obj", 32)
    angles = generate_motion(GaitParams("trot"), 3, instance.skeleton).rotations

    def pose_input(a):  # as generate(..., mesh=...) does
        return instance.pose_input(a, subject.root_rotation.expand(a.shape[0], 3), subject.root_translation.expand(a.shape[0], 3))

    out = tmp_path / "gen"
    write_motions(out, subject, [{"name": "motion_000", "angles": angles, "faces": instance.input_mesh.faces}], {"run": "none"},
                  pose_input=pose_input, resolution=32, spp=1, show_progress=False)
    summary = export_glb(out, tmp_path / "gen.glb")
    assert summary["motions"] == ["motion_000"] and summary["frames"] == [3]
    data = (tmp_path / "gen.glb").read_bytes()
    for t in range(3):
        written = load_mesh(out / "meshes" / "motion_000" / f"{t:07d}.ply").vertices
        posed, _ = skin_glb(data, 0, t / 10.0)
        assert posed.shape == written.shape
        err = np.abs(posed - written).max() / float(np.ptp(written, 0).max())
        assert 1e-7 < err < TRUNCATION_BOUND, (t, err)


def test_generated_instance_subject_takes_the_stage1_skinning(tmp_path):
    """A motions.json on the stage-1 instance: the instance and its skinning mode come from the stage-1 config
    behind the stage-2 run named in the file."""
    from ponymitsuba.config import apply_overrides, save_config
    from ponymitsuba.instance import prepare_instance
    from ponymitsuba.train.export import export_glb
    from ponymitsuba.train.task import preset

    stage1 = apply_overrides(preset("quick"), ["model.instance=builtin:1", "model.skinning=supp"])
    save_config(tmp_path / "s1" / "config.json", stage1)
    save_config(tmp_path / "s2" / "config.json", apply_overrides(preset("stage2-quick"), [f"init={tmp_path / 's1'}"]))
    frames = [{"bone_rotations": [[0.0, 0.0, 0.0]] * 20, "root": {"axis_angle": [0.0, 1.0, 0.0], "translation": [0.0, 0.0, 0.0]}}]
    doc = {"schema": "ponymitsuba motions v1", "run": str(tmp_path / "s2"), "subject": {"kind": "instance", "source": "builtin:1"},
           "motions": [{"name": "m", "frames": frames}]}
    (tmp_path / "motions.json").write_text(json.dumps(doc))
    export_glb(tmp_path / "motions.json", tmp_path / "i.glb")
    _, parts = skin_glb((tmp_path / "i.glb").read_bytes(), 0, 0.0)
    instance = prepare_instance("builtin:1", skinning="supp")
    index, weights = limit_influences(instance.weights.double().numpy(), 4)
    assert np.abs(parts["positions"] - instance.mesh.vertices).max() < 1e-6
    assert np.abs(parts["weights"] - weights).max() < 1e-6 and (parts["joints"] == index + 1)[weights > 0].all()
