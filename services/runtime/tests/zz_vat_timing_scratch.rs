use vla_runtime::layers::matmul_transposed;
fn expl() { let mut s = vec![0.5f32; 256*256];
    let t = std::time::Instant::now();
    for _ in 0..20 { for x in s.iter_mut() { *x = (*x - 1.0).exp(); } }
    eprintln!("exp: {:.3} ms each {}", t.elapsed().as_secs_f64() * 1e3/20.0, s[0]);
    let t = std::time::Instant::now();
    for _ in 0..20 { for x in s.iter_mut() { *x = libm::expf(*x - 1.0); } }
    eprintln!("libm expf: {:.3} ms each {}", t.elapsed().as_secs_f64() * 1e3/20.0, s[0]);
}
#[test]
fn timing() {
    expl();
    let a = vec![0.1f32; 256*12]; let b = vec![0.2f32; 256*12];
    let mut out = vec![0.0f32; 256*256];
    matmul_transposed(&a, 256, 12, &b, 256, &mut out, false);
    expl();
}
