"""The documented public names exist (a test that the public API has not lost a name)."""

from __future__ import annotations

import importlib

import pytest

#: the names other projects import; removing one is a breaking change
PUBLIC = {
    "ttp.geometry": [
        "LoopSubdivision",
        "ShapeError",
        "WeakPerspectiveCamera",
        "affine_to_weak_perspective",
        "as_dtype_of",
        "axis_angle_to_matrix",
        "axis_angle_to_quaternion",
        "check_choice",
        "check_faces",
        "check_tensor",
        "check_values",
        "face_areas",
        "face_normals",
        "geodesic_distance",
        "is_closed",
        "keypoint_matrix",
        "load_keypoints",
        "load_mesh",
        "loop_subdivide",
        "matrix_to_axis_angle",
        "matrix_to_quaternion",
        "matrix_to_rotation_6d",
        "mesh_edges",
        "nearest_rotation",
        "normalize_verts",
        "save_mesh",
        "quaternion_to_axis_angle",
        "quaternion_to_matrix",
        "random_rotation",
        "rotation_6d_to_matrix",
        "so3_exp",
        "so3_hat",
        "so3_left_jacobian",
        "so3_left_jacobian_inverse",
        "so3_log",
        "so3_right_jacobian",
        "so3_right_jacobian_inverse",
        "so3_vee",
        "standardize_quaternion",
        "vertex_adjacency",
        "vertex_normals",
    ],
    "ttp.solvers": [
        "PoseDeformSolver",
        "PoseSolver",
        "RidgeDeformSolver",
        "SolverOutput",
        "solve_from_keypoints",
    ],
    "ttp.render": [
        "Fragments",
        "TexturedRender",
        "interpolate",
        "lambertian",
        "rasterize",
        "render_mirrored_texture",
        "render_shaded",
        "render_texture",
        "soft_silhouette",
        "vertex_visibility",
        "visible_vertices",
    ],
    "ttp.losses": [
        "ARAPLoss",
        "AffineWarp",
        "camera_flip_loss",
        "camera_loss",
        "chamfer_consistency_loss",
        "chamfer_coverage_loss",
        "cycle_loss",
        "deformation_loss",
        "equivariance_loss",
        "keypoint_reprojection_loss",
        "mask_loss",
        "perceptual_loss",
        "pixel_matrix_to_ndc",
        "random_affine_matrices",
        "random_affine_ndc",
        "silhouette_distance_field",
        "soft_iou_loss",
        "texture_l1_loss",
        "texture_ssim_loss",
        "visibility_loss",
        "warp_affine_ndc",
    ],
    "ttp.metrics": [
        "HideOneQueries",
        "HideOneResult",
        "Similarity2D",
        "SimilarityAlignment",
        "aligned_vertex_error",
        "hide_one_pck",
        "hide_one_predictions",
        "hide_one_queries",
        "keypoint_pck",
        "keypoint_pck_per_keypoint",
        "mask_iou",
        "nrsfm_error",
        "procrustes_mean_2d",
        "rotation_error",
        "similarity_align",
        "similarity_align_2d",
        "solid_voxels",
        "stack_frames",
        "transfer_pck",
        "unstack_frames",
        "voxel_iou",
    ],
    "ttp.models": [
        "TERMS",
        "CMRBaseline",
        "DeformableShapeModel",
        "EquivarianceWarps",
        "FitHistory",
        "LossWeights",
        "METRICS",
        "MeshReconstructor",
        "Reconstruction",
        "Renders",
        "ResNet18Encoder",
        "RigidFactorization",
        "SoftArgmaxPointHead",
        "TTP",
        "TrainConfig",
        "TrainResult",
        "Trainer",
        "TrainingObjective",
        "TrainingStep",
        "atomic_save",
        "atomic_save_figure",
        "atomic_write",
        "atomic_write_text",
        "camera_frame_shapes",
        "check_writable_directory",
        "canonical_view",
        "evaluate",
        "fit_shape_model",
        "object_frame_shapes",
        "per_image_metrics",
        "render_reconstruction",
        "rigid_factorization",
        "seed_everything",
        "silhouette_sigma",
        "summarize",
    ],
    "ttp.data": [
        "CUBKeypoints",
        "CUB_KEYPOINT_FLIP",
        "CategoryTemplate",
        "ImageCollection",
        "PoseDistribution",
        "SyntheticCategory",
        "bend_modes",
        "bird_template",
        "camera_from_batch",
        "cub_split",
        "flip_keypoints",
        "keypoint_flip_from_names",
        "load_cub_keypoints",
        "load_template",
        "mirror_permutation",
        "normalize_by_box",
        "part_weights",
        "synthetic_cub_keypoints",
        "write_image_collection",
    ],
}


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_public_names_exist(module: str) -> None:
    mod = importlib.import_module(module)
    missing = [name for name in PUBLIC[module] if not hasattr(mod, name)]
    assert not missing, f"{module} lost {missing}"


@pytest.mark.parametrize("module", sorted(PUBLIC))
def test_all_lists_exactly_the_public_names(module: str) -> None:
    mod = importlib.import_module(module)
    assert sorted(mod.__all__) == sorted(PUBLIC[module])
    for name in mod.__all__:
        assert getattr(mod, name).__doc__, f"{module}.{name} has no docstring"


def test_subpackages_listed() -> None:
    import ttp

    assert sorted(ttp.SUBPACKAGES) == sorted(m.split(".")[1] for m in PUBLIC)
