//! SE(3) helpers for the pose fields: rot_6d, Gram-Schmidt, 4×4 pose matrices, relative poses.
//!
//! What it owns: the float64 pose arithmetic of `vla_foundry.data.robotics.utils` and
//! `ActionMapping._pose_to_absolute`, reproduced in NumPy's operation order so results agree with
//! the reference to ~1e-16. It does not know about field names or buffers (see `adapter`).
//!
//! In: xyz `[f64; 3]`, rot_6d `[f64; 6]`, 3×3 / 4×4 row-major matrices. Out: the same.
//! Spec: foundry-vla.md §3 ("6D rotation", "Relative actions"); golden README `policy_io` →
//! `poses.safetensors`.
//!
//! Conventions, all from the reference:
//! - rot_6d is the first two **rows** of the rotation matrix (not Zhou's columns).
//! - Decoding is Gram-Schmidt with `x / max(|x|, 1e-12)`: b1 = n(a1), b2 = n(a2 − (b1·a2) b1),
//!   b3 = b1 × b2, rows b1, b2, b3. Norms and dots are left-to-right sums of squares/products,
//!   the cross product is `a1·b2 − a2·b1` etc. without FMA, which is what NumPy does for 3-vectors.
//! - Relative poses are `inv(T_ref) · T` with a general LU inverse (`np.linalg.inv`), not the
//!   rigid inverse; [`rigid_inverse`] is provided separately for callers that want it.

use crate::error::{PolicyError, Result};

/// 3×3 row-major matrix.
pub type Mat3 = [[f64; 3]; 3];
/// 4×4 row-major homogeneous matrix.
pub type Mat4 = [[f64; 4]; 4];

/// Norm floor of the Gram-Schmidt normalization.
pub const GS_EPS: f64 = 1e-12;

/// `matrix_to_rot_6d`: the first two rows, flattened.
pub fn matrix_to_rot6d(r: &Mat3) -> [f64; 6] {
    [r[0][0], r[0][1], r[0][2], r[1][0], r[1][1], r[1][2]]
}

fn normalize3(x: [f64; 3]) -> [f64; 3] {
    let n = (x[0] * x[0] + x[1] * x[1] + x[2] * x[2]).sqrt();
    let d = if n > GS_EPS || n.is_nan() { n } else { GS_EPS };
    [x[0] / d, x[1] / d, x[2] / d]
}

/// `rot_6d_to_matrix`: Gram-Schmidt on the two rows, third row their cross product.
pub fn rot6d_to_matrix(v: &[f64; 6]) -> Mat3 {
    let a1 = [v[0], v[1], v[2]];
    let a2 = [v[3], v[4], v[5]];
    let b1 = normalize3(a1);
    let dot = b1[0] * a2[0] + b1[1] * a2[1] + b1[2] * a2[2];
    let b2 = normalize3([
        a2[0] - dot * b1[0],
        a2[1] - dot * b1[1],
        a2[2] - dot * b1[2],
    ]);
    let b3 = [
        b1[1] * b2[2] - b1[2] * b2[1],
        b1[2] * b2[0] - b1[0] * b2[2],
        b1[0] * b2[1] - b1[1] * b2[0],
    ];
    [b1, b2, b3]
}

/// `to_pose_matrix`: [GS(rot_6d) | xyz; 0 0 0 1].
pub fn to_pose_matrix(xyz: &[f64; 3], rot6d: &[f64; 6]) -> Mat4 {
    let r = rot6d_to_matrix(rot6d);
    [
        [r[0][0], r[0][1], r[0][2], xyz[0]],
        [r[1][0], r[1][1], r[1][2], xyz[1]],
        [r[2][0], r[2][1], r[2][2], xyz[2]],
        [0.0, 0.0, 0.0, 1.0],
    ]
}

/// `pose_to_9d`: translation column and the first two rows of the rotation block.
pub fn pose_to_9d(t: &Mat4) -> ([f64; 3], [f64; 6]) {
    (
        [t[0][3], t[1][3], t[2][3]],
        [t[0][0], t[0][1], t[0][2], t[1][0], t[1][1], t[1][2]],
    )
}

/// Plain 4×4 product, each entry summed left to right.
pub fn matmul4(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, cell) in row.iter_mut().enumerate() {
            *cell = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j] + a[i][3] * b[3][j];
        }
    }
    out
}

/// General inverse by LU with partial pivoting (the LAPACK `gesv` route `np.linalg.inv` takes):
/// the pivot is the first largest magnitude in the column; a zero pivot is an error.
// Index loops mirror the textbook elimination; iterator forms would obscure the pivoting.
#[allow(clippy::needless_range_loop)]
pub fn inverse_lu(m: &Mat4) -> Result<Mat4> {
    let mut lu = *m;
    let mut perm = [0usize, 1, 2, 3];
    for k in 0..4 {
        let mut p = k;
        for i in k + 1..4 {
            if lu[i][k].abs() > lu[p][k].abs() {
                p = i;
            }
        }
        if lu[p][k] == 0.0 || !lu[p][k].is_finite() {
            return Err(PolicyError::SingularMatrix { column: k });
        }
        lu.swap(k, p);
        perm.swap(k, p);
        let pivot = lu[k][k];
        for i in k + 1..4 {
            // LAPACK scales the column by the reciprocal of the pivot.
            lu[i][k] *= 1.0 / pivot;
            let l = lu[i][k];
            for j in k + 1..4 {
                lu[i][j] -= l * lu[k][j];
            }
        }
    }
    let mut inv = [[0.0; 4]; 4];
    for col in 0..4 {
        // Solve L U x = P e_col.
        let mut x = [0.0; 4];
        for (i, xi) in x.iter_mut().enumerate() {
            *xi = if perm[i] == col { 1.0 } else { 0.0 };
        }
        for i in 1..4 {
            for j in 0..i {
                x[i] -= lu[i][j] * x[j];
            }
        }
        for i in (0..4).rev() {
            for j in i + 1..4 {
                x[i] -= lu[i][j] * x[j];
            }
            x[i] /= lu[i][i];
        }
        for (i, &xi) in x.iter().enumerate() {
            inv[i][col] = xi;
        }
    }
    Ok(inv)
}

/// `invert_homogeneous_transform`: [Rᵀ | −Rᵀ t]. Exact only for orthonormal R.
#[allow(clippy::needless_range_loop)]
pub fn rigid_inverse(t: &Mat4) -> Mat4 {
    let mut out = [[0.0; 4]; 4];
    for i in 0..3 {
        for j in 0..3 {
            out[i][j] = t[j][i];
        }
    }
    for i in 0..3 {
        out[i][3] = -(out[i][0] * t[0][3] + out[i][1] * t[1][3] + out[i][2] * t[2][3]);
    }
    out[3][3] = 1.0;
    out
}

/// `calculate_relative_pose`: `inv(T_ref) · T`.
pub fn calculate_relative_pose(pose: &Mat4, reference: &Mat4) -> Result<Mat4> {
    Ok(matmul4(&inverse_lu(reference)?, pose))
}

/// `apply_relative_pose`: `T_ref · T_rel`.
pub fn apply_relative_pose(relative: &Mat4, reference: &Mat4) -> Mat4 {
    matmul4(reference, relative)
}

/// The adapter's `_pose_to_relative` for one timestep: absolute xyz/rot_6d → relative to the
/// reference, both Gram-Schmidt'ed through [`to_pose_matrix`] first.
pub fn pose_to_relative(
    xyz: &[f64; 3],
    rot6d: &[f64; 6],
    reference_inverse: &Mat4,
) -> ([f64; 3], [f64; 6]) {
    pose_to_9d(&matmul4(reference_inverse, &to_pose_matrix(xyz, rot6d)))
}

/// `ActionMapping._pose_to_absolute` for one timestep: `T_ref · T_rel`, split into xyz and the
/// (not re-orthonormalized) first two rows.
pub fn pose_to_absolute(
    relative_xyz: &[f64; 3],
    relative_rot6d: &[f64; 6],
    reference_xyz: &[f64; 3],
    reference_rot6d: &[f64; 6],
) -> ([f64; 3], [f64; 6]) {
    let reference = to_pose_matrix(reference_xyz, reference_rot6d);
    pose_to_9d(&apply_relative_pose(
        &to_pose_matrix(relative_xyz, relative_rot6d),
        &reference,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_round_trip_through_rot6d() {
        let r = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]];
        assert_eq!(rot6d_to_matrix(&matrix_to_rot6d(&r)), r);
    }

    #[test]
    fn zero_rows_stay_zero_instead_of_nan() {
        let m = rot6d_to_matrix(&[0.0; 6]);
        assert!(m.iter().flatten().all(|&x| x == 0.0));
    }

    #[test]
    fn lu_inverse_inverts_and_rejects_singular() {
        let t = to_pose_matrix(&[1.0, -2.0, 3.0], &[0.6, 0.8, 0.0, -0.8, 0.6, 0.0]);
        let inv = inverse_lu(&t).unwrap();
        let id = matmul4(&inv, &t);
        for (i, row) in id.iter().enumerate() {
            for (j, &v) in row.iter().enumerate() {
                assert!((v - if i == j { 1.0 } else { 0.0 }).abs() < 1e-15);
            }
        }
        let rigid = rigid_inverse(&t);
        for (a, b) in inv.iter().flatten().zip(rigid.iter().flatten()) {
            assert!((a - b).abs() < 1e-15);
        }
        let mut s = t;
        s[3] = [0.0; 4];
        assert!(matches!(
            inverse_lu(&s),
            Err(PolicyError::SingularMatrix { .. })
        ));
    }
}
