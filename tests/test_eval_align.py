"""Scoring a cloud from an SfM frame: similarity alignment to the GT cameras; GT depth by ray casting."""
import numpy as np

from mvsrecon.eval.align import align_points, model_centers
from mvsrecon.eval.ground_truth import depth_from_mesh
from mvsrecon.scene.colmap import write_colmap_model
from mvsrecon.scene.model import Scene, View


def _scene(T_list):
    K = np.array([[100.0, 0, 31.5], [0, 100.0, 23.5], [0, 0, 1]])
    return Scene(views=[View(name=f"{i}.png", image_path=f"{i}.png", width=64, height=48, K=K, T=T)
                        for i, T in enumerate(T_list)])


def test_alignment_undoes_a_known_similarity(tmp_path):
    rng = np.random.default_rng(0)
    gt_T = []
    for i in range(5):
        T = np.eye(4)
        T[:3, 3] = rng.normal(size=3)
        gt_T.append(T)
    # the "SfM" frame: world scaled by 0.5 and rotated 90 degrees about z: x_sfm = s R x_gt
    s, R = 0.5, np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    sfm_T = []
    for T in gt_T:
        S = np.eye(4)
        S[:3, :3] = T[:3, :3] @ R.T
        S[:3, 3] = s * T[:3, 3]
        sfm_T.append(S)
    write_colmap_model(_scene(sfm_T), tmp_path / "sparse")
    centers = model_centers(tmp_path / "sparse")
    gt_cams = [{"name": f"{i}.png", "T": T.tolist()} for i, T in enumerate(gt_T)]
    for i, T in enumerate(gt_T):
        assert np.allclose(centers[f"{i}.png"], s * R @ (-T[:3, 3]), atol=1e-9)
    p_gt = np.array([[1.0, 2.0, 3.0]])
    moved, info = align_points(s * p_gt @ R.T, tmp_path, gt_cams)
    assert np.allclose(moved, p_gt, atol=1e-9)
    assert info["aligned_cameras"] == 5 and np.isclose(info["alignment_scale"], 2.0)


def test_depth_from_mesh_of_a_plane():
    # the plane z = 4 as two big triangles, camera at the origin looking down +z
    v = np.array([[-50.0, -50, 4], [50, -50, 4], [50, 50, 4], [-50, 50, 4]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    K = np.array([[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]])
    d = depth_from_mesh(v, f, K, np.eye(4), 8, 6)
    assert d.shape == (6, 8) and np.allclose(d, 4.0, atol=1e-5)  # z-depth, not ray length
    T = np.eye(4)
    T[2, 3] = 10.0  # the camera 10 units behind: plane at z = 14 in its frame
    assert np.allclose(depth_from_mesh(v, f, K, T, 8, 6), 14.0, atol=1e-4)
