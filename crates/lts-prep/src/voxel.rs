//! Voxel-grid downsampling (one centroid per occupied voxel), on lts-core's voxel grid.

use lts_core::voxel::{VoxelGrid, VoxelRounding, downsample_sorted};

/// One point per occupied voxel of edge `voxel_m` (the centroid of its points), in the
/// lexicographic order of the voxel indices (deterministic, spatially coherent). Voxel indices
/// are `floor(x * (1 / voxel_m))`; the input as is when `voxel_m` is not positive.
pub(crate) fn downsample(points: &[[f32; 3]], voxel_m: f64) -> Vec<[f32; 3]> {
    if voxel_m.is_nan() || voxel_m <= 0.0 {
        return points.to_vec();
    }
    downsample_sorted(
        points,
        VoxelGrid::new(voxel_m, VoxelRounding::TimesReciprocal),
    )
}
