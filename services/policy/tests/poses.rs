//! `poses.safetensors`: rot_6d, Gram-Schmidt (incl. degenerate inputs), pose matrices, relative
//! poses via the LU inverse, the rigid inverse and the server's decode path, all float64.
//! README tolerance: 1e-12 for well-conditioned cases; the chaotic degenerate row 11 is compared
//! bitwise.

mod common;

use common::{assert_close, policy_io_dir, Tensors};
use vla_policy::poses::{
    apply_relative_pose, calculate_relative_pose, matmul4, matrix_to_rot6d, pose_to_9d,
    pose_to_absolute, rigid_inverse, rot6d_to_matrix, to_pose_matrix, Mat3, Mat4,
};

fn fixture() -> Option<Tensors> {
    Some(Tensors::open(&policy_io_dir()?.join("poses.safetensors")))
}

fn mat3(v: &[f64]) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for (i, x) in v.iter().enumerate().take(9) {
        m[i / 3][i % 3] = *x;
    }
    m
}

fn mat4(v: &[f64]) -> Mat4 {
    let mut m = [[0.0; 4]; 4];
    for (i, x) in v.iter().enumerate().take(16) {
        m[i / 4][i % 4] = *x;
    }
    m
}

fn flat3(m: &Mat3) -> Vec<f64> {
    m.iter().flatten().copied().collect()
}

fn flat4(m: &Mat4) -> Vec<f64> {
    m.iter().flatten().copied().collect()
}

fn a3(v: &[f64]) -> [f64; 3] {
    v[..3].try_into().unwrap()
}

fn a6(v: &[f64]) -> [f64; 6] {
    v[..6].try_into().unwrap()
}

const TOL: f64 = 1e-12;

#[test]
fn rot6d_takes_rows_and_gram_schmidt_rebuilds_them() {
    let Some(t) = fixture() else { return };
    let (_, r) = t.f64("rot.R");
    let (_, want6) = t.f64("rot.rot6d");
    let (_, want_r) = t.f64("rot.R_from_rot6d");
    for i in 0..16 {
        let got = matrix_to_rot6d(&mat3(&r[i * 9..]));
        assert_eq!(
            got.to_vec(),
            want6[i * 6..(i + 1) * 6].to_vec(),
            "rot6d row {i}"
        );
        let back = rot6d_to_matrix(&got);
        assert_close(
            &format!("R_from_rot6d {i}"),
            &flat3(&back),
            &want_r[i * 9..(i + 1) * 9],
            TOL,
            0.0,
        );
    }
    let (_, s6) = t.f64("rot.single_rot6d");
    assert_eq!(matrix_to_rot6d(&mat3(&r[27..36])).to_vec(), s6);
    let (_, sr) = t.f64("rot.single_R_from_rot6d");
    assert_close("single", &flat3(&rot6d_to_matrix(&a6(&s6))), &sr, TOL, 0.0);
}

#[test]
fn noisy_6d_inputs_become_proper_rotations() {
    let Some(t) = fixture() else { return };
    let (_, x) = t.f64("gs.noisy_rot6d");
    let (_, want) = t.f64("gs.R");
    let (_, det) = t.f64("gs.det");
    for i in 0..16 {
        let m = rot6d_to_matrix(&a6(&x[i * 6..]));
        assert_close(
            &format!("gs {i}"),
            &flat3(&m),
            &want[i * 9..(i + 1) * 9],
            TOL,
            0.0,
        );
        let d = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        assert!((d - det[i]).abs() < 1e-12, "det {i}: {d} vs {}", det[i]);
    }
}

#[test]
fn degenerate_6d_inputs_follow_the_epsilon_rule() {
    let Some(t) = fixture() else { return };
    let (_, x) = t.f64("degenerate.rot6d");
    let (_, want) = t.f64("degenerate.R");
    for i in 0..12 {
        let got = flat3(&rot6d_to_matrix(&a6(&x[i * 6..])));
        let w = &want[i * 9..(i + 1) * 9];
        match i {
            // Ill-conditioned (a2 nearly parallel to a1): README suggests rtol ~1e-8.
            6 => assert_close("degenerate 6", &got, w, 1e-12, 1e-8),
            // Chaotic: a 1e-16 residual over eps 1e-12; only the exact op order reproduces it.
            11 => {
                let bits: Vec<u64> = got.iter().map(|v| v.to_bits()).collect();
                let want_bits: Vec<u64> = w.iter().map(|v| v.to_bits()).collect();
                assert_eq!(
                    bits, want_bits,
                    "degenerate 11 bitwise: got {got:?}, want {w:?}"
                );
            }
            _ => assert_close(&format!("degenerate {i}"), &got, w, TOL, 0.0),
        }
    }
    // a1 = 0 and all-zero rows stay finite (b1 = 0 instead of NaN).
    assert!(want[..9].iter().all(|v| v.is_finite()));
}

#[test]
fn pose_matrices_and_relative_poses_match() {
    let Some(t) = fixture() else { return };
    let (_, xyz) = t.f64("rel.xyz");
    let (_, rot) = t.f64("rel.rot6d");
    let (_, ref_xyz) = t.f64("rel.ref_xyz");
    let (_, ref_rot) = t.f64("rel.ref_rot6d");
    let ref_m = to_pose_matrix(&a3(&ref_xyz), &a6(&ref_rot));
    assert_close(
        "ref pose",
        &flat4(&ref_m),
        &t.f64("rel.ref_pose_matrix").1,
        TOL,
        0.0,
    );
    assert_close(
        "single pose",
        &flat4(&ref_m),
        &t.f64("single.pose_matrix").1,
        TOL,
        0.0,
    );

    let (_, poses) = t.f64("rel.pose_matrices");
    let (_, rel) = t.f64("rel.relative_pose_matrices");
    let (_, rel_rigid) = t.f64("rel.relative_pose_matrices_rigid_inverse");
    let (_, rel_xyz) = t.f64("rel.relative_xyz");
    let (_, rel_rot) = t.f64("rel.relative_rot6d");
    let (_, rec) = t.f64("rel.recomposed_pose_matrices");
    let (_, rec_xyz) = t.f64("rel.recomposed_xyz");
    let (_, rec_rot) = t.f64("rel.recomposed_rot6d");
    for i in 0..11 {
        let p = to_pose_matrix(&a3(&xyz[i * 3..]), &a6(&rot[i * 6..]));
        assert_close(
            &format!("pose {i}"),
            &flat4(&p),
            &poses[i * 16..(i + 1) * 16],
            TOL,
            0.0,
        );
        let r = calculate_relative_pose(&p, &ref_m).unwrap();
        assert_close(
            &format!("relative {i}"),
            &flat4(&r),
            &rel[i * 16..(i + 1) * 16],
            TOL,
            0.0,
        );
        let rr = matmul4(&rigid_inverse(&ref_m), &p);
        assert_close(
            &format!("rigid {i}"),
            &flat4(&rr),
            &rel_rigid[i * 16..(i + 1) * 16],
            TOL,
            0.0,
        );
        let (x9, r9) = pose_to_9d(&r);
        assert_close(
            &format!("rel xyz {i}"),
            &x9,
            &rel_xyz[i * 3..(i + 1) * 3],
            TOL,
            0.0,
        );
        assert_close(
            &format!("rel rot {i}"),
            &r9,
            &rel_rot[i * 6..(i + 1) * 6],
            TOL,
            0.0,
        );
        let back = apply_relative_pose(&mat4(&rel[i * 16..]), &ref_m);
        assert_close(
            &format!("recomposed {i}"),
            &flat4(&back),
            &rec[i * 16..(i + 1) * 16],
            TOL,
            0.0,
        );
        let (bx, br) = pose_to_9d(&back);
        assert_close(
            &format!("rec xyz {i}"),
            &bx,
            &rec_xyz[i * 3..(i + 1) * 3],
            TOL,
            0.0,
        );
        assert_close(
            &format!("rec rot {i}"),
            &br,
            &rec_rot[i * 6..(i + 1) * 6],
            TOL,
            0.0,
        );
    }
}

#[test]
fn a_far_non_orthonormal_reference_still_matches() {
    let Some(t) = fixture() else { return };
    let (_, xyz) = t.f64("rel.xyz");
    let (_, rot) = t.f64("rel.rot6d");
    let (_, fx) = t.f64("rel_far.ref_xyz");
    let (_, fr) = t.f64("rel_far.ref_rot6d_noisy");
    let ref_m = to_pose_matrix(&a3(&fx), &a6(&fr));
    assert_close(
        "far ref",
        &flat4(&ref_m),
        &t.f64("rel_far.ref_pose_matrix").1,
        1e-12,
        0.0,
    );
    let (_, rel) = t.f64("rel_far.relative_pose_matrices");
    let (_, rx) = t.f64("rel_far.relative_xyz");
    let (_, rr) = t.f64("rel_far.relative_rot6d");
    let (_, cx) = t.f64("rel_far.recomposed_xyz");
    let (_, cr) = t.f64("rel_far.recomposed_rot6d");
    for i in 0..11 {
        let p = to_pose_matrix(&a3(&xyz[i * 3..]), &a6(&rot[i * 6..]));
        let r = calculate_relative_pose(&p, &ref_m).unwrap();
        // Translations of ~1e3 m: 1e-12 relative.
        assert_close(
            &format!("far rel {i}"),
            &flat4(&r),
            &rel[i * 16..(i + 1) * 16],
            1e-12,
            1e-12,
        );
        let (x9, r9) = pose_to_9d(&r);
        assert_close(
            &format!("far rel xyz {i}"),
            &x9,
            &rx[i * 3..(i + 1) * 3],
            1e-12,
            1e-12,
        );
        assert_close(
            &format!("far rel rot {i}"),
            &r9,
            &rr[i * 6..(i + 1) * 6],
            1e-12,
            0.0,
        );
        let (bx, br) = pose_to_9d(&apply_relative_pose(&mat4(&rel[i * 16..]), &ref_m));
        assert_close(
            &format!("far rec xyz {i}"),
            &bx,
            &cx[i * 3..(i + 1) * 3],
            1e-12,
            1e-12,
        );
        assert_close(
            &format!("far rec rot {i}"),
            &br,
            &cr[i * 6..(i + 1) * 6],
            1e-12,
            0.0,
        );
    }
}

#[test]
fn server_decode_path_matches_after_f32_round_trip() {
    let Some(t) = fixture() else { return };
    let (_, rx) = t.f64("decode.relative_xyz_in");
    let (_, rr) = t.f64("decode.relative_rot6d_in");
    let (_, fx) = t.f64("decode.ref_xyz");
    let (_, fr) = t.f64("decode.ref_rot6d");
    let (_, ax) = t.f64("decode.absolute_xyz");
    let (_, ar) = t.f64("decode.absolute_rot6d");
    for i in 0..11 {
        let (x, r) = pose_to_absolute(&a3(&rx[i * 3..]), &a6(&rr[i * 6..]), &a3(&fx), &a6(&fr));
        assert_close(
            &format!("abs xyz {i}"),
            &x,
            &ax[i * 3..(i + 1) * 3],
            TOL,
            0.0,
        );
        assert_close(
            &format!("abs rot {i}"),
            &r,
            &ar[i * 6..(i + 1) * 6],
            TOL,
            0.0,
        );
    }
}
