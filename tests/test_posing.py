"""Rotations, forward kinematics and posing: gradients, rest pose, batching, locality."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from ponymitsuba.rig.refine import RigRefinement
from ponymitsuba.rig.rotations import (
    axis_angle_to_matrix,
    constrain_articulation,
    euler_xyz_to_matrix,
    matrix_to_axis_angle,
    matrix_to_euler_xyz,
    unconstrain_articulation,
)
from ponymitsuba.rig.skeleton import build_skeleton, rest_frames
from ponymitsuba.rig.skinning import (
    DEFAULT_TEMPERATURE,
    forward_kinematics,
    hard_weights,
    lbs,
    pose,
    posed_joints,
    skinning_weights,
)

F64 = torch.float64


def toy_quadruped(n_body=400, n_leg=60, seed=0):
    """Points of an ellipsoid body along z (head +z) with four vertical legs, y up."""
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n_body, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    body = d * [0.3, 0.25, 1.0] + [0.0, 0.2, 0.0]
    legs = []
    for sx, sz in ((1, 1), (1, -1), (-1, -1), (-1, 1)):
        y = rng.uniform(-0.9, 0.05, n_leg)
        a = rng.uniform(0, 2 * np.pi, n_leg)
        legs.append(np.stack([sx * 0.15 + 0.05 * np.cos(a), y, sz * 0.6 + 0.05 * np.sin(a)], 1))
    return np.concatenate([body] + legs)


@pytest.fixture(scope="module")
def toy():
    v = toy_quadruped()
    return torch.from_numpy(v), build_skeleton(v)


# ---------------------------------------------------------------- rotations
def test_euler_xyz_is_rx_ry_rz():
    torch.manual_seed(0)
    a = torch.randn(5, 3, dtype=F64)
    r = euler_xyz_to_matrix(a)
    ref = Rotation.from_euler("XYZ", a.numpy()).as_matrix()  # intrinsic X, Y, Z = Rx @ Ry @ Rz
    np.testing.assert_allclose(r.numpy(), ref, atol=1e-12)
    rx = euler_xyz_to_matrix(torch.tensor([0.3, 0.0, 0.0], dtype=F64))
    assert rx[0, 0] == 1 and rx[1, 2] == pytest.approx(-math.sin(0.3))
    small = torch.randn(5, 3, dtype=F64) * 0.5
    torch.testing.assert_close(matrix_to_euler_xyz(euler_xyz_to_matrix(small)), small)


def test_axis_angle_matches_scipy_and_is_smooth_at_zero():
    torch.manual_seed(1)
    aa = torch.randn(6, 3, dtype=F64)
    np.testing.assert_allclose(axis_angle_to_matrix(aa).numpy(), Rotation.from_rotvec(aa.numpy()).as_matrix(), atol=1e-12)
    torch.testing.assert_close(matrix_to_axis_angle(axis_angle_to_matrix(aa * 0.5)), aa * 0.5)
    zero = torch.zeros(1, 3, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (zero,))
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (torch.full((1, 3), 1e-5, dtype=F64, requires_grad=True),))


def test_constraint_map_limits():
    raw = torch.tensor([-1e4, -10.0, 0.0, 10.0, 1e4], dtype=F64)[:, None, None].expand(5, 20, 3)
    ang = constrain_articulation(raw)
    assert ang.shape == (5, 20, 3)
    deg = ang * 180 / math.pi
    torch.testing.assert_close(deg[2], torch.zeros(20, 3, dtype=F64))
    assert torch.allclose(deg[4, :8], torch.full((8, 3), 60.0, dtype=F64))  # spine: every axis to 60
    assert torch.allclose(deg[4, 8:, 0], torch.full((12,), 60.0, dtype=F64))  # leg flexion: 60
    assert torch.allclose(deg[4, 8:, 1:], torch.full((12, 2), 18.0, dtype=F64))  # leg side, twist: 18
    assert deg[3, 0, 0] == pytest.approx(60 * math.tanh(1.0))  # scale 0.1 before tanh
    torch.testing.assert_close(deg[0], -deg[4])
    angles = constrain_articulation(torch.randn(3, 20, 3, dtype=F64) * 5)
    torch.testing.assert_close(constrain_articulation(unconstrain_articulation(angles)), angles)


# ---------------------------------------------------------------- posing
def _random_pose_inputs(skel, n_vert=30, seed=0):
    g = torch.Generator().manual_seed(seed)
    joints = skel.joints + 0.02 * torch.randn(skel.joints.shape, generator=g, dtype=F64)
    # vertices near the bones (random points on random bones, jittered)
    heads, tails = skel.segments(joints)
    b = torch.randint(0, skel.num_bones, (n_vert,), generator=g)
    t = torch.rand(n_vert, 1, generator=g, dtype=F64)
    verts = heads[b] * (1 - t) + tails[b] * t + 0.05 * torch.randn(n_vert, 3, generator=g, dtype=F64)
    rot = 0.4 * torch.randn(skel.num_bones, 3, generator=g, dtype=F64)
    root_aa = torch.randn(3, generator=g, dtype=F64)
    root_t = torch.randn(3, generator=g, dtype=F64)
    return verts, joints, rot, root_aa, root_t


@pytest.mark.parametrize("mode", ["supp", "public"])
def test_pose_gradcheck(toy, mode):
    _, skel = toy
    verts, joints, rot, root_aa, root_t = _random_pose_inputs(skel)
    offsets = torch.zeros_like(joints)
    log_tau = torch.tensor(math.log(DEFAULT_TEMPERATURE[mode]), dtype=F64)

    def f(rot, root_aa, root_t, offsets, log_tau):
        return pose(verts, skel, rot, root_aa, root_t, joints=joints + offsets, temperature=log_tau.exp(),
                    mode=mode, root_format="axis_angle")

    inputs = tuple(x.clone().requires_grad_(True) for x in (rot, root_aa, root_t, offsets, log_tau))
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-6)
    # the gradients are not trivially zero
    out = f(*inputs)
    grads = torch.autograd.grad(out.pow(2).sum(), inputs)
    for name, g in zip(("rotations", "root rotation", "root translation", "joint offsets", "temperature"), grads):
        assert g.abs().max() > 1e-6, name


def test_refinement_module_gradcheck(toy):
    _, skel = toy
    verts, _, rot, root_aa, root_t = _random_pose_inputs(skel, seed=3)
    rig = RigRefinement(skel, mode="public", dtype=F64)
    with torch.no_grad():
        rig.joint_offsets.normal_(0, 0.02, generator=torch.Generator().manual_seed(0))

    off = rig.joint_offsets.detach().clone().requires_grad_(True)
    lt = rig.log_temperature.detach().clone().requires_grad_(True)
    r = rot.clone().requires_grad_(True)

    def g(off, lt, r):  # what the module computes, as a function of its parameters
        joints = rig.base_joints + off
        w = skinning_weights(verts, joints, skel, lt.exp(), "public")
        return pose(verts, skel, r, axis_angle_to_matrix(root_aa), root_t, weights=w, joints=joints)

    assert torch.autograd.gradcheck(g, (off, lt, r), eps=1e-6, atol=1e-6)
    # the module computes the same thing, and its regulariser is the mean squared offset
    with torch.no_grad():
        rig.joint_offsets.copy_(off)
        rig.log_temperature.copy_(lt)
    torch.testing.assert_close(rig.pose(verts, rot, axis_angle_to_matrix(root_aa), root_t), g(off, lt, r).detach())
    assert rig.regulariser().item() == pytest.approx((off.detach() ** 2).mean().item())
    rig.pose(verts, rot, axis_angle_to_matrix(root_aa), root_t).sum().backward()
    assert rig.joint_offsets.grad.abs().max() > 0 and rig.log_temperature.grad.abs() > 0


@pytest.mark.parametrize("mode", ["supp", "public"])
def test_rest_pose_is_identity(toy, mode):
    verts, skel = toy
    out = pose(verts, skel, torch.zeros(20, 3, dtype=F64), torch.eye(3, dtype=F64), torch.zeros(3, dtype=F64), mode=mode)
    assert (out - verts).abs().max() < 1e-12
    transforms = forward_kinematics(skel.joints, skel, torch.zeros(20, 3, dtype=F64))
    assert (transforms - torch.eye(4, dtype=F64)).abs().max() < 1e-12
    # rest frames: orthonormal, right-handed, forward along the bone
    heads, tails = skel.segments()
    frames = rest_frames(heads, tails)
    rot = frames[:, :3, :3]
    torch.testing.assert_close(rot.transpose(-1, -2) @ rot, torch.eye(3, dtype=F64).expand(20, 3, 3))
    assert torch.allclose(torch.linalg.det(rot), torch.ones(20, dtype=F64))
    fwd = (tails - heads) / (tails - heads).norm(dim=-1, keepdim=True)
    torch.testing.assert_close(rot[:, :, 2], fwd)
    torch.testing.assert_close(frames[:, :3, 3], heads)


def test_batching_matches_loops(toy):
    verts, skel = toy
    g = torch.Generator().manual_seed(7)
    n, t = 3, 4
    rest = verts[None] + 0.01 * torch.randn(n, *verts.shape, generator=g, dtype=F64)  # (N, V, 3)
    joints = skel.joints[None] + 0.02 * torch.randn(n, *skel.joints.shape, generator=g, dtype=F64)
    rot = 0.3 * torch.randn(n, t, 20, 3, generator=g, dtype=F64)
    root = axis_angle_to_matrix(torch.randn(n, t, 3, generator=g, dtype=F64))
    trans = torch.randn(n, t, 3, generator=g, dtype=F64)
    weights = skinning_weights(rest, joints, skel, mode="public")  # (N, V, 20)
    batched = pose(rest[:, None], skel, rot, root, trans, weights=weights[:, None], joints=joints[:, None])
    assert batched.shape == (n, t, verts.shape[0], 3)
    for i in range(n):
        w_i = skinning_weights(rest[i], joints[i], skel, mode="public")
        torch.testing.assert_close(w_i, weights[i], rtol=0, atol=1e-14)
        for k in range(t):
            single = pose(rest[i], skel, rot[i, k], root[i, k], trans[i, k], weights=w_i, joints=joints[i])
            torch.testing.assert_close(batched[i, k], single, rtol=0, atol=1e-12)
    # shared rest mesh over frames only (the single-product LBS path)
    frames = pose(verts, skel, rot[0], root[0], trans[0], mode="public")
    for k in range(t):
        torch.testing.assert_close(frames[k], pose(verts, skel, rot[0, k], root[0, k], trans[0, k], mode="public"),
                                   rtol=0, atol=1e-12)
    # the per-instance refinement module batches the same way
    rig = RigRefinement(skel, mode="public", batch_shape=(n,), dtype=F64)
    with torch.no_grad():
        rig.joint_offsets.copy_(joints - skel.joints)
    torch.testing.assert_close(rig.pose(rest[:, None], rot, root, trans), batched, rtol=0, atol=1e-12)


def test_single_bone_moves_only_its_subtree(toy):
    verts, skel = toy
    weights = hard_weights(skinning_weights(verts, skel.joints, skel, mode="public"))
    owner = weights.argmax(-1)
    for bone in (3, 7, 9, 13):  # root-attached front / back spine, a mid leg bone, a leg top
        rot = torch.zeros(20, 3, dtype=F64)
        rot[bone] = torch.tensor([0.5, 0.3, -0.4], dtype=F64)
        out = pose(verts, skel, rot, weights=weights)
        moved = (out - verts).norm(dim=-1) > 1e-9
        subtree = torch.tensor([bone] + skel.descendants(bone))
        in_subtree = torch.isin(owner, subtree)
        assert in_subtree.any() and (~in_subtree).any()
        assert not moved[~in_subtree].any(), f"bone {bone}: vertices outside its subtree moved"
        assert moved[in_subtree].all(), f"bone {bone}: vertices of its subtree stayed"
        # the bone pivots about its first joint: that joint stays, its end joint moves rigidly
        pj = posed_joints(skel.joints, skel, rot)
        first, second = skel.bones[bone]
        torch.testing.assert_close(pj[first], skel.joints[first])
        length = (skel.joints[second] - skel.joints[first]).norm()
        torch.testing.assert_close((pj[second] - pj[first]).norm(), length)
        assert (pj[second] - skel.joints[second]).norm() > 1e-3


def test_fk_matches_public_chain_composition(toy):
    """S_b = prod over the chain (root-most first) of A_i R_i A_i^-1, as the public skinning composes it."""
    _, skel = toy
    g = torch.Generator().manual_seed(2)
    rot = 0.5 * torch.randn(20, 3, generator=g, dtype=F64)
    ours = forward_kinematics(skel.joints, skel, rot)
    heads, tails = skel.segments()
    frames = rest_frames(heads, tails)
    for b in range(20):
        m = torch.eye(4, dtype=F64)
        for i in skel.chain(b):  # leaf first, as the public loop
            r4 = torch.eye(4, dtype=F64)
            r4[:3, :3] = euler_xyz_to_matrix(rot[i])
            m = frames[i] @ r4 @ torch.linalg.inv(frames[i]) @ m
        torch.testing.assert_close(ours[b], m, rtol=0, atol=1e-12)


def test_lbs_is_weighted_sum_of_transforms():
    g = torch.Generator().manual_seed(4)
    v = torch.randn(2, 10, 3, generator=g, dtype=F64)
    w = torch.softmax(torch.randn(2, 10, 5, generator=g, dtype=F64), -1)
    m = torch.randn(2, 5, 4, 4, generator=g, dtype=F64)
    v4 = torch.cat([v, torch.ones(2, 10, 1, dtype=F64)], -1)
    ref = torch.einsum("nvk,nkij,nvj->nvi", w, m, v4)[..., :3]
    torch.testing.assert_close(lbs(v, w, m), ref)
    torch.testing.assert_close(lbs(v[0], w[0], m), torch.einsum("vk,nkij,vj->nvi", w[0], m, v4[0])[..., :3])


def test_a_symmetric_refinement_moves_mirror_side_joints_as_mirror_images():
    """`RigRefinement(symmetric=True)` on a mirror-symmetric mesh: whatever the offsets, a leg joint is
    its partner's mirror image (x negated), the spine keeps x = 0, the skinning weights of mirrored
    vertices are the partner bones' weights, and an offset already symmetric is used as it is."""
    from ponymitsuba.rig.skeleton import LEG_PARTNERS, leg_bones, mirror_joints

    generator = torch.Generator().manual_seed(0)
    points = torch.from_numpy(toy_quadruped())
    half = points[points[:, 0] > 0]  # the left side; the mesh is it and its mirror image
    flip = torch.tensor([-1.0, 1.0, 1.0], dtype=F64)
    vertices = torch.cat([half, half * flip])  # vertex i + n is vertex i mirrored
    skeleton = build_skeleton(vertices.numpy())
    partner = mirror_joints(skeleton)
    base = skeleton.joints
    assert torch.allclose(base, base[partner] * flip, atol=1e-9)  # the heuristic skeleton of a symmetric mesh is symmetric
    assert sorted(partner) == list(range(skeleton.num_joints)) and partner != list(range(skeleton.num_joints))

    rig = RigRefinement(skeleton, mode="public", dtype=F64, symmetric=True)
    with torch.no_grad():
        rig.joint_offsets.normal_(0, 0.05, generator=generator)
    joints = rig.joints()
    torch.testing.assert_close(joints, joints[partner] * flip, rtol=0, atol=1e-9)
    spine = [j for j in range(skeleton.num_joints) if partner[j] == j]
    torch.testing.assert_close(joints[spine, 0], base[spine, 0], rtol=0, atol=1e-12)
    weights = rig.weights(vertices)
    bone_partner = list(range(skeleton.num_bones))
    for leg, other in LEG_PARTNERS.items():
        for bone, other_bone in zip(leg_bones(leg), leg_bones(other)):
            bone_partner[bone] = other_bone
    n = len(half)
    torch.testing.assert_close(weights[n:], weights[:n][:, bone_partner], rtol=0, atol=1e-9)

    symmetric = 0.5 * (rig.joint_offsets + rig.joint_offsets[..., partner, :] * flip)
    free = RigRefinement(skeleton, mode="public", dtype=F64)
    with torch.no_grad():
        free.joint_offsets.copy_(symmetric)
        rig.joint_offsets.copy_(symmetric)
    torch.testing.assert_close(rig.joints(), free.joints(), rtol=0, atol=1e-12)
    assert rig.regulariser().item() == pytest.approx(free.regulariser().item())
    with torch.no_grad():
        free.joint_offsets.normal_(0, 0.05, generator=generator)
    assert (free.joints() - free.joints()[partner] * flip).abs().max() > 0.01  # free, the sides differ
