//! Seeded Gaussian noise for the flow sampler.
//!
//! The sampler's only randomness is its initial noise. The runtime takes that noise as an input
//! so results are reproducible; this module is the generator used when a request gives a seed
//! instead. The stream is ChaCha8 → standard normal, so a seed means the same noise on every
//! machine and in every process (the router, a flow worker, a test).

use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// `len` standard-normal f32 samples drawn from `seed`.
pub fn gaussian_noise(seed: u64, len: usize) -> Vec<f32> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    (0..len).map(|_| StandardNormal.sample(&mut rng)).collect()
}

/// `len` samples of `N(mean, std²)` drawn in parallel chunks, each chunk with its own stream
/// derived from `seed`, so the values are the same for any thread count (random weights of the
/// init-model presets).
pub fn normal_values(len: usize, mean: f32, std: f32, seed: u64) -> Vec<f32> {
    use rayon::prelude::*;
    const CHUNK: usize = 1 << 16;
    let mut out = vec![mean; len];
    let Ok(dist) = rand_distr::Normal::new(mean, std) else {
        return out;
    };
    out.par_chunks_mut(CHUNK)
        .enumerate()
        .for_each(|(i, chunk)| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ ((i as u64 + 1) << 32));
            for v in chunk {
                *v = dist.sample(&mut rng);
            }
        });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_gives_same_noise_and_other_seeds_differ() {
        let a = gaussian_noise(7, 64);
        assert_eq!(a, gaussian_noise(7, 64));
        assert_ne!(a, gaussian_noise(8, 64));
        let mean = a.iter().sum::<f32>() / 64.0;
        assert!(
            mean.abs() < 0.5,
            "mean {mean} is not that of a standard normal"
        );
    }
}
