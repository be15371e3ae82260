"""SO(3), the weak-perspective camera and mesh utilities; imports nothing else from ttp.

Example:
    >>> import torch
    >>> from ttp.geometry import so3_exp, so3_log
    >>> w = torch.tensor([0.1, 0.2, 0.3])
    >>> torch.allclose(so3_log(so3_exp(w)), w)
    True
"""

from .camera import WeakPerspectiveCamera
from .conversions import (
    axis_angle_to_matrix,
    axis_angle_to_quaternion,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    quaternion_to_axis_angle,
    quaternion_to_matrix,
    rotation_6d_to_matrix,
    standardize_quaternion,
)
from .mesh import (
    LoopSubdivision,
    face_areas,
    face_normals,
    is_closed,
    keypoint_matrix,
    load_keypoints,
    load_mesh,
    loop_subdivide,
    mesh_edges,
    normalize_verts,
    save_mesh,
    save_points,
    vertex_adjacency,
    vertex_normals,
)
from .procrustes import affine_to_weak_perspective, nearest_rotation
from .so3 import (
    geodesic_distance,
    random_rotation,
    so3_exp,
    so3_hat,
    so3_left_jacobian,
    so3_left_jacobian_inverse,
    so3_log,
    so3_right_jacobian,
    so3_right_jacobian_inverse,
    so3_vee,
)
from .validation import (
    ShapeError,
    all_finite,
    as_dtype_of,
    check_choice,
    check_faces,
    check_rotation,
    check_tensor,
    check_values,
)

__all__ = [
    "LoopSubdivision",
    "ShapeError",
    "WeakPerspectiveCamera",
    "affine_to_weak_perspective",
    "all_finite",
    "as_dtype_of",
    "axis_angle_to_matrix",
    "axis_angle_to_quaternion",
    "check_choice",
    "check_faces",
    "check_rotation",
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
    "quaternion_to_axis_angle",
    "quaternion_to_matrix",
    "random_rotation",
    "rotation_6d_to_matrix",
    "save_mesh",
    "save_points",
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
]
