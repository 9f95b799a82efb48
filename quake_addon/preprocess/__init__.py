"""Preprocessing of a scan spot's LRF data into point clouds (thesis 3.2.3).

The distance image D and intensity image R stay on the native grid (scanline x step); D is
denoised by the trilateral filter guided by R, points P are ranges times beam directions, normals N
come from Eq. 3.4 on the grid, and (P, colour, N) become a point cloud.  Distances are never
resampled; equirectangular views are for display only.

- :mod:`.range_geometry`: beam directions, grid points, spot poses, equirectangular views.
- :mod:`.trilateral_filter`: the filter, a Gaussian baseline, and filter-quality metrics.
- :mod:`.normals`: Eq. 3.4 normals, colour-coded normal images, angle errors.
- :mod:`.point_cloud`: :class:`PointCloud`, PLY writing, PLY / PCD reading.
- :mod:`.panorama`: stitching the camera frames into an equirectangular panorama (3.2.2).
- :mod:`.pipeline`: a whole scan session, spot by spot, into the reconstruction's inputs.
- :mod:`.evaluation`: the checks against an emulated session's ground truth (the only module here
  that reads it).

The re-exported function ``trilateral_filter`` hides the module of the same name as an attribute of
this package; ``from quake_addon.preprocess.trilateral_filter import ...`` still works.
"""
from .normals import grid_normals, normal_angle_errors, normal_image
from .point_cloud import PointCloud, PointCloudError, from_grid, read_point_cloud, write_ply
from .range_geometry import (DMIN_MM, FRONT_STEP, STEPS, STEPS_PER_TURN, beam_directions, equirect_directions,
                             equirect_view, front_half_mask, grid_points, is_full_turn, ray_origins,
                             spot_pose_matrix, step_angles, valid_ranges)
from .trilateral_filter import (INTENSITY_MAX, edge_migration, filter_ranges_mm, gaussian_range_filter,
                                range_errors, trilateral_filter)

__all__ = ["grid_normals", "normal_angle_errors", "normal_image", "PointCloud", "PointCloudError", "from_grid",
           "read_point_cloud", "write_ply", "DMIN_MM", "FRONT_STEP", "STEPS", "STEPS_PER_TURN", "beam_directions",
           "equirect_directions", "equirect_view", "front_half_mask", "grid_points", "is_full_turn",
           "ray_origins", "spot_pose_matrix", "step_angles", "valid_ranges", "INTENSITY_MAX", "edge_migration",
           "filter_ranges_mm", "gaussian_range_filter", "range_errors", "trilateral_filter"]
