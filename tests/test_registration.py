"""Registration building blocks (cfw_learn.pbd) vs brute-force references, and the localization bars."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.csgraph
import scipy.spatial
import torch
from scipy.spatial.transform import Rotation

import cfw_learn as cl
from cfw_learn import pbd
from cfw_learn.pbd import _registration

RNG = np.random.default_rng(0)


def test_check_cloud_and_empty_inputs():
    with pytest.raises(ValueError, match="source is empty"):
        pbd.register(np.zeros((0, 3)), RNG.normal(size=(100, 3)))
    with pytest.raises(ValueError, match="target has 2 finite points"):
        pbd.register(RNG.normal(size=(100, 3)), np.array([[0, 0, 0], [1, 1, 1], [np.nan, 0, 0]]))
    with pytest.raises(ValueError, match="points is empty"):
        pbd.voxel_downsample(np.zeros((0, 3)), 0.01)
    with pytest.raises(ValueError, match="global_method"):
        pbd.register(RNG.normal(size=(100, 3)), RNG.normal(size=(100, 3)), global_method="fpfh")


def test_voxel_downsample_vs_bruteforce():
    p = RNG.uniform(-0.5, 0.5, (3000, 3))
    out = pbd.voxel_downsample(p, 0.1)
    groups: dict = {}
    for x in p:
        groups.setdefault(tuple(np.floor((x - p.min(0)) / 0.1).astype(int)), []).append(x)
    ref = np.array([np.mean(v, axis=0) for v in groups.values()])
    np.testing.assert_allclose(np.sort(out, axis=0), np.sort(ref, axis=0), atol=1e-12, err_msg="voxel centroids")


def test_statistical_outliers_vs_bruteforce():
    p = np.vstack([RNG.normal(size=(500, 3)) * 0.05, RNG.uniform(-2, 2, (10, 3))])
    kept, mask = pbd.remove_statistical_outliers(p, k=8, std_ratio=2.0)
    D = scipy.spatial.distance.cdist(p, p)
    m = np.sort(D, axis=1)[:, 1:9].mean(1)
    np.testing.assert_array_equal(mask, m <= m.mean() + 2 * m.std(), err_msg="mask vs brute force")
    assert not mask[500:].any() and len(kept) == mask.sum()


def test_normals_plane_and_sphere():
    u = RNG.normal(size=(2000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    n = pbd.estimate_normals(0.3 * u, k=12, viewpoint=[0, 0, 0])
    assert np.min(np.sum(n * -u, axis=1)) > 0.98, "sphere normals = radial, oriented to the centre viewpoint"
    pl, inl = pbd.segment_plane(np.vstack([np.c_[RNG.uniform(size=(800, 2)), np.zeros(800)], RNG.normal(size=(50, 3))]),
                               0.005)  # fmt: skip
    np.testing.assert_allclose(np.abs(pl[:3]), [0, 0, 1], atol=1e-9, err_msg="plane normal")
    assert inl[:800].all()


def test_euclidean_clusters_vs_bruteforce():
    p = np.vstack([RNG.normal(size=(200, 3)) * 0.02 + c for c in ([0, 0, 0], [1, 0, 0], [0, 1, 0])])
    cl_ = pbd.euclidean_clusters(p, 0.03)
    A = scipy.spatial.distance.cdist(p, p) < 0.03
    n, lab = scipy.sparse.csgraph.connected_components(A, directed=False)
    assert sorted(len(c) for c in cl_) == sorted(np.bincount(lab).tolist())


def test_kabsch_single_step_vs_scipy_align():
    S = RNG.normal(size=(50, 3))
    R = Rotation.random(random_state=1).as_matrix()
    Y = S @ R.T + [0.1, -0.2, 0.3] + RNG.normal(size=(50, 3)) * 1e-3
    T = _registration._kabsch(torch.as_tensor(S), torch.as_tensor(Y), torch.ones(50, dtype=torch.float64)).numpy()
    ref, _ = Rotation.align_vectors(Y - Y.mean(0), S - S.mean(0))
    np.testing.assert_allclose(T[:3, :3], ref.as_matrix(), atol=1e-10, err_msg="Kabsch vs scipy align_vectors")
    np.testing.assert_allclose(T[:3, 3], Y.mean(0) - T[:3, :3] @ S.mean(0), atol=1e-12, err_msg="translation")


@pytest.mark.parametrize("method", ["point_to_plane", "point_to_point"])
def test_icp_recovers_small_offset(method, device):
    model, normals = pbd.mould_solid().surface(0.004, seed=0)
    T_true = cl.make_transform(cl.axis_angle_to_matrix(np.array([0.05, -0.03, 0.08])), np.array([0.01, -0.008, 0.005]))
    src = (model[::3] - T_true[:3, 3]) @ T_true[:3, :3]  # T_true maps src onto the model
    r = pbd.icp(src, model, normals, max_correspondence_distance=0.03, max_iterations=100, method=method, device=device)
    t, a = pbd.transform_error(r.T, T_true)
    assert t < 1e-4 and a < 0.01, (t, a)


def test_nearest_cpu_matches_bruteforce():
    tgt, q = RNG.normal(size=(500, 3)), RNG.normal(size=(300, 3))
    d, i = _registration._Nearest(tgt, torch.device("cpu"))(torch.as_tensor(q))
    D = scipy.spatial.distance.cdist(q, tgt)
    np.testing.assert_array_equal(i.numpy(), D.argmin(1), err_msg="nearest index")
    np.testing.assert_allclose(d.numpy(), D.min(1), atol=1e-12, err_msg="nearest distance")


def test_rotation_grid_covers_so3():
    R = pbd.rotation_grid(1024)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    q = Rotation.from_matrix(R).as_quat()
    test = Rotation.random(2000, random_state=2).as_quat()
    gap = np.degrees(2 * np.arccos(np.clip(np.abs(test @ q.T).max(1), -1, 1))).max()
    assert gap < 22.0, f"largest distance of a random rotation to the grid {gap:.1f}°"


@pytest.mark.parametrize("name", ["kr10_base", "mould"])
def test_localize_from_partial_scribbles(name):
    """Acceptance: KR10 base and mould from a partial noisy scribble cloud: <= 2 mm, <= 0.5° (torch path, no Open3D)."""
    solid = {"kr10_base": pbd.kr10_base_solid, "mould": pbd.mould_solid}[name]()
    model, normals = solid.surface(0.002, seed=0)
    T_true = pbd.random_pose(11)
    region = {"kr10_base": lambda p: (p[:, 2] > 0.003) & (p[:, 1] > -0.05), "mould": lambda p: p[:, 2] > 0.003}[name]
    scan, _ = pbd.simulate_scribbles(solid, T_true, 12, region=region, noise_m=3e-4, outlier_fraction=0.02, seed=5)
    T, res = pbd.localize(scan, model, normals, global_method="multistart", refine="torch")
    t, a = pbd.transform_error(T, T_true)
    assert res.path == "multistart+torch-icp"
    assert t <= 2e-3 and a <= 0.5, (name, t, a)
    assert res.accepted and res.penetration == 0.0, (res.fitness, res.penetration)


@pytest.fixture(scope="module")
def mould():
    solid = pbd.mould_solid()
    return solid, *solid.surface(0.002, seed=0)


def test_penetration_vs_sdf(mould):
    """Reference: the solid's exact signed distance. Outside points never count; deep inside points do, but for a
    few beside a concave edge (a rib on the top face), whose nearest samples on the rib's side face away."""
    solid, model, normals = mould
    p = RNG.uniform([-0.2, -0.15, -0.05], [0.2, 0.15, 0.15], (10000, 3))
    sdf = solid.sdf(p)
    depth = 0.008
    assert pbd.penetration(p[sdf > 0], model, normals, depth) == 0.0
    assert pbd.penetration(p[sdf < -2 * depth], model, normals, depth) >= 0.98
    np.testing.assert_allclose(
        pbd.penetration(p, model, normals, depth),
        np.mean(sdf < -depth),
        atol=0.01,
        err_msg="fraction inside vs the SDF",
    )
    with pytest.raises(ValueError, match="target_normals must have shape"):
        pbd.penetration(p, model, normals[:10], depth)


def _mould_scan(mould, seed, outliers=0.1):
    solid, model, normals = mould
    rng = np.random.default_rng(seed)
    T_true = pbd.random_pose(rng)
    scan, _ = pbd.simulate_scribbles(
        solid,
        T_true,
        12,
        region=lambda p: (p[:, 2] > 0.003) & (p[:, 1] > -0.09),
        noise_m=3e-4,
        outlier_fraction=outliers,
        seed=rng,
    )
    return T_true, scan


def _fitness(x, model):
    return float((scipy.spatial.cKDTree(model).query(x)[0] < 0.004).mean())


@pytest.mark.parametrize("seed", range(2))
def test_penetration_catches_flipped_mould_not_true_pose(mould, seed):
    """10 % lifted-pen outliers: the true pose puts no stroke inside the mould; a 180° flip (ICP-refined from a turn
    about x (the 80 mm / 180° flips of the localization study) or z through the block centre) puts over 5 % inside."""
    solid, model, normals = mould
    T_true, scan = _mould_scan(mould, seed)
    src = (scan - T_true[:3, 3]) @ T_true[:3, :3]  # object frame
    assert pbd.penetration(src, model, normals, 0.004) == 0.0, "a good fit is never rejected by the check"
    c = np.array([0.0, 0.0, 0.04])
    for axis in np.eye(3)[[0, 2]]:
        R = cl.axis_angle_to_matrix(np.pi * axis)
        T = cl.make_transform(R, c - R @ c)
        for dist in (0.024, 0.012, 0.004, 0.002):
            T = pbd.icp(src, model, normals, T, dist, 60).T
        assert pbd.transform_error(T, np.eye(4))[1] > 90, "ICP stayed in the flipped basin"
        x = src @ T[:3, :3].T + T[:3, 3]
        assert pbd.penetration(x, model, normals, 0.004) > 0.05, (axis, _fitness(x, model))


def test_register_penetration_check_flags_a_flip_that_passes_the_fitness_gate(mould):
    """A seeded trial (10 % outliers) whose best multistart hypotheses are wrong: the mould upside down (81 mm /
    180°, fitness 0.68). With the fitness gate lowered to 0.6 that flip passes it and, without the penetration
    check, is returned as accepted; with the check (18 % of the strokes inside the part) it is flagged."""
    solid, model, normals = mould
    T_true, scan = _mould_scan(mould, 1001)
    kw = {"global_method": "multistart", "refine": "torch", "min_fitness": 0.6}
    T, res = pbd.localize(scan, model, normals, 0.004, max_penetration=None, **kw)
    assert res.accepted and pbd.transform_error(T, T_true)[1] > 90, (res.fitness, res.penetration)
    with pytest.warns(UserWarning, match="result not accepted"):
        T, res = pbd.localize(scan, model, normals, 0.004, **kw)
    t, a = pbd.transform_error(T, T_true)
    assert not res.accepted and res.penetration > 0.05 and res.fitness >= 0.6, (t, a, res.fitness, res.penetration)
    with pytest.raises(ValueError, match="max_penetration"):
        pbd.register(scan, model, normals, max_penetration=2.0)


def test_open3d_icp_matches_ours():
    if not pbd.open3d_available():
        pytest.skip("open3d (optional extra 'pbd') is not usable here")
    import open3d as o3d

    # torch point-to-plane ICP vs Open3D's on the same problem
    tgt, n = pbd.mould_solid().surface(0.004, seed=0)
    T0 = cl.make_transform(cl.axis_angle_to_matrix(np.array([0.03, 0.02, -0.04])), np.array([0.004, 0.0, -0.003]))
    src = tgt[::4] @ T0[:3, :3].T + T0[:3, 3]
    ours = pbd.icp(src, tgt, n, max_correspondence_distance=0.02, max_iterations=60).T
    pt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(tgt))
    pt.normals = o3d.utility.Vector3dVector(n)
    reg = o3d.pipelines.registration
    theirs = reg.registration_icp(o3d.geometry.PointCloud(o3d.utility.Vector3dVector(src)), pt, 0.02, np.eye(4),
                                  reg.TransformationEstimationPointToPlane(),
                                  reg.ICPConvergenceCriteria(1e-12, 1e-12, 60)).transformation  # fmt: skip
    np.testing.assert_allclose(ours, np.asarray(theirs), atol=1e-6, err_msg="torch ICP vs Open3D ICP")
    np.testing.assert_allclose(ours, cl.invert_transform(T0), atol=1e-6, err_msg="ICP vs truth")


def test_open3d_requested_but_missing(monkeypatch):
    monkeypatch.setattr(_registration, "open3d_available", lambda: False)
    with pytest.raises(ValueError, match=r"pip install 'cfw-learn\[pbd\]'"):
        pbd.register(RNG.normal(size=(100, 3)), RNG.normal(size=(100, 3)), global_method="open3d")
