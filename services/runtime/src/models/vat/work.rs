//! The arithmetic of one VAT forward ([`Work`]), counted from the config as the model computes
//! it: the vision stream over every camera's patches, the action stream's queries with its keys
//! and values over the visual tokens, the FiLM MLP when it is not folded into a table at load,
//! and the L1 regression head.

use crate::work::Work;

use super::VatConfig;

impl VatConfig {
    /// A forward of `batch` samples; `film_unfolded` credits the per-block FiLM MLP that a model
    /// loaded with FiLM folded ([`super::LoadOptions::fold_film`]) does not run.
    pub fn work(&self, batch: usize, film_unfolded: bool) -> Work {
        let (d, h, layers) = (self.dim, self.mlp_hidden, self.depth_run);
        let (p, nv, na) = (
            self.patches(),
            batch * self.visual_tokens(),
            batch * self.action_tokens(),
        );
        let mut w = Work::default();
        w.gemm(nv, 3 * self.patch * self.patch, d, 1);
        // Vision stream.
        w.gemm(nv, d, 3 * d, layers);
        w.gemm(nv, d, d, layers);
        w.gemm(nv, d, h, layers);
        w.gemm(nv, h, d, layers);
        // Action stream: its queries, the keys/values over the visual tokens, its MLP.
        w.gemm(na, d, d, layers);
        w.gemm(nv, d, 2 * d, layers);
        w.gemm(na, d, d, layers);
        w.gemm(na, d, h, layers);
        w.gemm(na, h, d, layers);
        if film_unfolded {
            w.gemm(batch, d, self.film_hidden, layers);
            w.gemm(batch, self.film_hidden, 2 * d, layers);
        }
        let rows = batch * self.chunk;
        w.gemm(rows, self.head_in(), self.head_hidden, 1);
        w.gemm(
            rows,
            self.head_hidden,
            self.head_hidden,
            self.head_resblocks,
        );
        w.gemm(rows, self.head_hidden, self.head_out, 1);
        let vision = 4.0 * (batch * self.cameras * p * p * d) as f64;
        let action = 4.0 * (na * self.visual_tokens() * d) as f64;
        w.attention((vision + action) * layers as f64);
        w
    }
}
