//! The arithmetic of each Foundry-VLA stage ([`Work`]), counted from the config as the stages
//! compute it: the ViT over every image, then the projector on the shuffled tokens; the LLM over
//! every prompt token, but its last layer's output and MLP on the action-token row alone (spec
//! §1.6, step 4); the flow head over its whole sequence at every step, but the last layer's
//! output and MLP on the action rows only.

use crate::work::Work;

use super::FoundryVlaConfig;

impl FoundryVlaConfig {
    /// The vision stage on `images` images.
    pub fn vision_work(&self, images: usize) -> Work {
        let v = &self.vit;
        let (p, d) = (v.patches(), v.dim);
        let rows = images * p;
        let mut w = Work::default();
        w.gemm(rows, 3 * v.patch * v.patch, d, 1);
        w.gemm(rows, d, 3 * d, v.layers);
        w.gemm(rows, d, d, v.layers);
        w.gemm(rows, d, v.mlp_dim, v.layers);
        w.gemm(rows, v.mlp_dim, d, v.layers);
        w.gemm(
            images * v.tokens_per_image(),
            d * v.shuffle * v.shuffle,
            self.llm.dim,
            1,
        );
        w.attention(4.0 * (images * p * p) as f64 * (d * v.layers) as f64);
        w
    }

    /// The llm stage on prompts of `seqs` tokens each, the action token included.
    pub fn llm_work(&self, seqs: &[usize]) -> Work {
        let t = &self.llm;
        let (d, f, l) = (t.dim, t.ffn_dim, t.layers);
        let (batch, rows) = (seqs.len(), seqs.iter().sum::<usize>());
        let squares: f64 = seqs.iter().map(|&s| s as f64 * s as f64).sum();
        let mut w = Work::default();
        w.gemm(rows, d, 3 * d, l);
        w.gemm(rows, d, d, l - 1);
        w.gemm(rows, d, 2 * f, l - 1);
        w.gemm(rows, f, d, l - 1);
        // The last layer computes only the action-token row.
        w.gemm(batch, d, d, 1);
        w.gemm(batch, d, 2 * f, 1);
        w.gemm(batch, f, d, 1);
        w.attention(4.0 * (squares * (d * (l - 1)) as f64 + (rows * d) as f64));
        w
    }

    /// The flow stage on `batch` requests sampled in `steps` steps.
    pub fn flow_work(&self, batch: usize, steps: usize) -> Work {
        let t = &self.head;
        let (d, f, l) = (t.dim, t.ffn_dim, t.layers);
        let (seq, horizon) = (self.head_seq_len(), self.horizon());
        let rows = batch * seq;
        let mut w = Work::default();
        w.gemm(batch * self.cond_tokens(), self.cond_dim(), d, steps);
        w.gemm(batch * horizon, self.action_dim, d, steps);
        w.gemm(rows, d, 3 * d, l * steps);
        w.gemm(rows, d, d, (l - 1) * steps);
        w.gemm(rows, d, 2 * f, (l - 1) * steps);
        w.gemm(rows, f, d, (l - 1) * steps);
        w.gemm(batch * horizon, d, d, steps);
        w.gemm(batch * horizon, d, 2 * f, steps);
        w.gemm(batch * horizon, f, d, steps);
        w.gemm(batch * horizon, d, self.action_dim, steps);
        let scores = (batch * seq * seq * d * (l - 1) + batch * horizon * seq * d) as f64;
        w.attention(4.0 * scores * steps as f64);
        w
    }
}

#[cfg(test)]
mod tests {
    use super::super::init::Preset;
    use super::*;
    use crate::precision::Precision;

    fn full_size() -> FoundryVlaConfig {
        let (exp, vlm) = Preset::FoundryVla1_7b.config();
        FoundryVlaConfig::resolve(&exp, &vlm).unwrap()
    }

    /// Weights the products of `w` read, as a parameter count.
    fn weights(w: &Work) -> f64 {
        w.weight_bytes(Precision::F32) / 4.0
    }

    fn near(got: f64, want: f64, what: &str) {
        // Biases, norms and the ViT's position table are parameters but no product's weight.
        let off = (got - want).abs() / want;
        assert!(
            off < 0.005,
            "{what}: products read {got} weights, the spec counts {want}"
        );
    }

    #[test]
    fn one_request_reads_each_weight_of_its_stage_once_as_the_spec_counts_them() {
        let cfg = full_size();
        // shared/spec/foundry-vla.md §4, "Parameter totals": the ViT and the projector.
        near(
            weights(&cfg.vision_work(1)),
            85_704_960.0 + 6_291_456.0,
            "vision",
        );
        // §1.1: 1.233 B LLM parameters beside its embeddings (§4 counts them with the head).
        near(weights(&cfg.llm_work(&[560])), 1.233e9, "llm");
        // §4: the head and condition_encode; time_encoding is a table lookup.
        near(
            weights(&cfg.flow_work(1, 1)),
            308_381_696.0 + 8_389_632.0,
            "flow",
        );
    }

    #[test]
    fn a_batch_is_the_sum_of_its_requests() {
        let cfg = full_size();
        let flops = |w: Work| w.flops();
        assert_eq!(flops(cfg.vision_work(8)), 8.0 * flops(cfg.vision_work(1)));
        let (a, b) = (cfg.llm_work(&[300]), cfg.llm_work(&[560]));
        let both = flops(cfg.llm_work(&[300, 560]));
        assert!((both - a.flops() - b.flops()).abs() < 1e-9 * both);
        assert_eq!(
            flops(cfg.flow_work(16, 8)),
            16.0 * flops(cfg.flow_work(1, 8))
        );
        assert_eq!(flops(cfg.flow_work(1, 8)), 8.0 * flops(cfg.flow_work(1, 1)));
    }
}
