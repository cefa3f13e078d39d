//! The flow stage: conditioning + proprioception + past actions + noise → an action chunk
//! (`models/diffusion_policy/diffusion_policy.py`, `FlowMatchingScheduler`).
//!
//! In, per request: the backbone conditioning `[k · llm_dim]`, normalised proprioception
//! `[past + 1, P]`, the action window `[T, A]` whose first `past` rows (where `past_mask` is
//! true) hold the normalised past actions, and the initial noise `[T, A]`. Out: the denoised,
//! normalised window `[T, A]`, past rows included, `T = past + 1 + future`.
//!
//! The sampler (rectified flow, velocity prediction; shared/spec/foundry-vla.md §2):
//! `x₀ = actions·m + noise·(1 − m)` (unclamped); `step = max(1, N_train / steps)`; for
//! `t = N_train − 1, N_train − 1 − step, … > 0`: look up the **learned** time embedding row
//! `time_encoding[t]`, build the head sequence `[cond tokens | proprio tokens | action tokens]`
//! with RoPE positions over the whole concatenation, read the velocity from `output_layer` on the
//! last layer's pre-final-norm output at the last `T` positions, then
//! `x = clamp(x − v · step / N_train, lo, hi)` and re-impose the past rows.
//! Conditioning tokens: `add` → `condition_encode(cond + time)` (one token); `concat` →
//! `condition_encode(time)`, `condition_encode(cond)` (two tokens, time first).
//!
//! Requests are batched across robots: every step runs one packed head pass for all of them,
//! which is why this stage gains the most from batching (a few dozen tokens per request). The
//! sampler runs on a team of threads, one per core (`crate::team`): each holds a share of the
//! head transformer's heads and MLP units ([`ShardedTransformer`]), so each step streams every
//! weight from memory once, without a fork-join per product. Large batches are instead cut into
//! one group of requests per thread, each group computing every shard itself; both ways run
//! the same products and sums, so a request's result does not depend on which one its batch took.

use std::sync::Mutex;

use crate::layers::Linear;
use crate::precision::{KernelKind, Precision};
use crate::team::{lock, run_groups, run_team};
use crate::trace::{record, Trace};
use crate::weights::Weights;
use crate::{Result, RuntimeError};

use super::config::{FoundryVlaConfig, StepConditioning};
use super::sharded::{Partials, ShardedTransformer, Share};
use super::transformer::{Scratch, Taps, Transformer};

/// Fewest requests per thread for which groups of requests beat a team: the partial sums a team
/// exchanges grow with the rows while the weight stream it saves does not. The bf16 head on two
/// cores, team against groups, back to back: batch 8 584–603 ms against 649–696, batch 12
/// 893–908 against 830–836, batch 16 1017–1024 against 970–1010 (batch 1: 211–222 ms as a
/// team, 275–283 ms before teams, when both cores split every product).
const MIN_REQUESTS_PER_GROUP: usize = 5;

/// One request's flow-stage input.
#[derive(Clone, Copy, Debug)]
pub struct FlowInput<'a> {
    /// Backbone conditioning `[k · llm_dim]`.
    pub conditioning: &'a [f32],
    /// Normalised proprioception `[past + 1, P]`.
    pub proprio: &'a [f32],
    /// Action window `[T, A]`; past rows hold the past actions, the rest is ignored.
    pub actions: &'a [f32],
    /// `[T]`, true where `actions` is given and kept.
    pub past_mask: &'a [bool],
    /// Initial noise `[T, A]` (only rows where the mask is false are used).
    pub noise: &'a [f32],
}

/// The integer timesteps of an `steps`-step sampler over `train_steps` training timesteps.
pub fn timesteps(train_steps: usize, steps: usize) -> (usize, Vec<usize>) {
    let step = (train_steps / steps.max(1)).max(1);
    let ts = (1..train_steps).rev().step_by(step).collect();
    (step, ts)
}

/// Time table, encoders, head transformer and output layer.
#[derive(Clone, Debug)]
pub struct ActionHead {
    cfg: FoundryVlaConfig,
    time_encoding: Vec<f32>,
    condition_encode: Linear,
    proprioception_encode: Linear,
    action_encode: Linear,
    output_layer: Linear,
    transformer: ShardedTransformer,
}

impl ActionHead {
    /// Loads the head from the checkpoint root: `transformer.*`, `time_encoding`, the encoders
    /// and `output_layer`.
    pub fn load(vb: &Weights, cfg: &FoundryVlaConfig) -> Result<Self> {
        let (dh, cond) = (cfg.head.dim, cfg.cond_dim());
        Ok(ActionHead {
            time_encoding: vb
                .pp("time_encoding")
                .get("weight", &[cfg.num_timesteps, cond])?,
            condition_encode: Linear::load(&vb.pp("condition_encode"), cond, dh, true)?,
            proprioception_encode: Linear::load(
                &vb.pp("proprioception_encode"),
                cfg.proprio_dim,
                dh,
                true,
            )?,
            action_encode: Linear::load(&vb.pp("action_encode"), cfg.action_dim, dh, true)?,
            output_layer: Linear::load(&vb.pp("output_layer"), dh, cfg.action_dim, true)?,
            // One shard per thread of the pool the model is loaded in.
            transformer: ShardedTransformer::new(
                Transformer::load(&vb.pp("transformer"), &cfg.head)?,
                rayon::current_num_threads(),
            )?,
            cfg: cfg.clone(),
        })
    }

    /// The precision the stage's products run in.
    pub fn precision(&self) -> Precision {
        self.output_layer.precision()
    }

    /// Threads a sampler run uses: the members of its team, or its groups of requests.
    pub fn team_size(&self) -> usize {
        self.transformer.members()
    }

    /// The bf16 kernel in use (`None` in f32).
    pub fn kernel(&self) -> Option<KernelKind> {
        self.output_layer.kernel()
    }

    /// Bytes of weights the stage holds (time table, encoders, transformer, output layer).
    pub fn weight_bytes(&self) -> usize {
        self.time_encoding.len() * 4
            + self.condition_encode.bytes()
            + self.proprioception_encode.bytes()
            + self.action_encode.bytes()
            + self.output_layer.bytes()
            + self.transformer.weight_bytes()
    }

    fn check(&self, index: usize, r: &FlowInput) -> Result<()> {
        let c = &self.cfg;
        let (t, a) = (c.horizon(), c.action_dim);
        let checks: [(&str, usize, usize, &[f32]); 4] = [
            (
                "conditioning",
                r.conditioning.len(),
                c.cond_dim(),
                r.conditioning,
            ),
            (
                "proprioception",
                r.proprio.len(),
                c.proprio_steps() * c.proprio_dim,
                r.proprio,
            ),
            ("actions", r.actions.len(), t * a, r.actions),
            ("noise", r.noise.len(), t * a, r.noise),
        ];
        for (name, got, want, values) in checks {
            if got != want {
                return Err(RuntimeError::input(
                    name,
                    format!("request {index}: expected {want} values, got {got}"),
                ));
            }
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Err(RuntimeError::input(
                    name,
                    format!("request {index}: value {i} is not finite"),
                ));
            }
        }
        if r.past_mask.len() != t {
            return Err(RuntimeError::input(
                "past_mask",
                format!(
                    "request {index}: expected {t} entries, got {}",
                    r.past_mask.len()
                ),
            ));
        }
        Ok(())
    }

    /// Runs the sampler for every request at once; returns `[requests, T, A]`.
    pub fn sample(
        &self,
        requests: &[FlowInput],
        steps: usize,
        trace: Option<&mut Trace>,
    ) -> Result<Vec<f32>> {
        let c = &self.cfg;
        if steps == 0 || steps >= c.num_timesteps {
            return Err(RuntimeError::input(
                "flow_steps",
                format!("must be in 1..{}, got {steps}", c.num_timesteps),
            ));
        }
        for (i, r) in requests.iter().enumerate() {
            self.check(i, r)?;
        }
        let members = self.transformer.members();
        // A traced run is one team: the trace records the batch's tensors as a whole.
        if trace.is_none() && requests.len() >= MIN_REQUESTS_PER_GROUP * members {
            let groups = run_groups(requests.len(), members, |range| {
                let partials = Partials::new(members);
                self.sample_checked(Share::All, &partials, &requests[range], steps, false, None)
            })?;
            return Ok(groups.concat());
        }
        let partials = Partials::new(members);
        // Member 0 records the trace: every member holds the whole state.
        let traced = trace.is_some();
        let trace = Mutex::new(trace);
        let mut results = run_team(members, |member| {
            let trace = if member.index() == 0 {
                lock(&trace).take()
            } else {
                None
            };
            self.sample_checked(
                Share::Member(member),
                &partials,
                requests,
                steps,
                traced,
                trace,
            )
        })?;
        Ok(results.swap_remove(0))
    }

    /// [`sample`](Self::sample) for requests already checked, computing the shards of `share`;
    /// `traced` runs every layer in full (as every member of a traced team must), and `trace`,
    /// when given, records it.
    #[allow(clippy::too_many_arguments)]
    fn sample_checked(
        &self,
        share: Share,
        partials: &Partials,
        requests: &[FlowInput],
        steps: usize,
        traced: bool,
        mut trace: Option<&mut Trace>,
    ) -> Vec<f32> {
        let c = &self.cfg;
        let b = requests.len();
        let (t_len, a, dh) = (c.horizon(), c.action_dim, c.head.dim);
        let (p_len, n_cond, cond_dim) = (c.proprio_steps(), c.cond_tokens(), c.cond_dim());
        let seq = c.head_seq_len();

        let proprio: Vec<f32> = requests
            .iter()
            .flat_map(|r| r.proprio.iter().copied())
            .collect();
        let proprio_tokens = self.proprioception_encode.forward(&proprio, b * p_len);
        record(&mut trace, |t| {
            t.set("proprio_tokens", vec![b, p_len, dh], proprio_tokens.clone())
        });

        let mut x: Vec<f32> = Vec::with_capacity(b * t_len * a);
        for r in requests {
            for (row, &keep) in r.past_mask.iter().enumerate() {
                let src = if keep { r.actions } else { r.noise };
                x.extend_from_slice(&src[row * a..(row + 1) * a]);
            }
        }
        record(&mut trace, |t| {
            t.set("x_init", vec![b, t_len, a], x.clone())
        });

        let (step_size, ts) = timesteps(c.num_timesteps, steps);
        let dt = step_size as f32 / c.num_timesteps as f32;
        record(&mut trace, |t| {
            t.set_i64(
                "step_timesteps",
                vec![ts.len()],
                ts.iter().map(|&s| s as i64).collect(),
            )
        });
        let seq_lens = vec![seq; b];
        let (lo, hi) = c.clamp;
        let mut scratch = Scratch::default();
        for &step_t in &ts {
            let time_row = &self.time_encoding[step_t * cond_dim..(step_t + 1) * cond_dim];
            let cond_in: Vec<f32> = match c.conditioning {
                StepConditioning::Add => requests
                    .iter()
                    .flat_map(|r| r.conditioning.iter().zip(time_row).map(|(a, b)| a + b))
                    .collect(),
                StepConditioning::Concat => requests
                    .iter()
                    .flat_map(|r| time_row.iter().chain(r.conditioning).copied())
                    .collect(),
            };
            let cond_tokens = self.condition_encode.forward(&cond_in, b * n_cond);
            let action_tokens = self.action_encode.forward(&x, b * t_len);
            let mut input = Vec::with_capacity(b * seq * dh);
            for r in 0..b {
                input.extend_from_slice(&cond_tokens[r * n_cond * dh..(r + 1) * n_cond * dh]);
                input.extend_from_slice(&proprio_tokens[r * p_len * dh..(r + 1) * p_len * dh]);
                input.extend_from_slice(&action_tokens[r * t_len * dh..(r + 1) * t_len * dh]);
            }
            // Every member of a traced team taps every layer, whichever of them records.
            let taps = if traced {
                Taps {
                    first_layer: 0,
                    tail: None,
                }
            } else {
                Taps {
                    first_layer: c.head.layers - 1,
                    tail: Some(t_len),
                }
            };
            if let Some(tr) = trace.as_deref_mut() {
                tr.push("time_embedding_rows", &[cond_dim], time_row);
                tr.push("step_cond_tokens", &[b, n_cond, dh], &cond_tokens);
                tr.push("step_action_tokens", &[b, t_len, dh], &action_tokens);
                tr.push("step_head_input", &[b, seq, dh], &input);
                tr.push("step_x_in", &[b, t_len, a], &x);
            }
            let mut out = self.transformer.forward_in(
                share,
                partials,
                input,
                &seq_lens,
                taps,
                traced,
                &mut scratch,
            );
            let last = if traced {
                let layers = out.layers.len();
                if let Some(tr) = trace.as_deref_mut() {
                    if let Some(normed) = &out.post_embed {
                        tr.push("step_head_post_embed_norm", &[b, seq, dh], normed);
                    }
                    tr.push(
                        "step_head_layer_outputs",
                        &[layers, b, seq, dh],
                        &out.layers.concat(),
                    );
                }
                super::transformer::tail_rows(&out.layers[layers - 1], &seq_lens, t_len, dh)
            } else {
                out.layers.pop().unwrap_or_default()
            };
            let velocity = self.output_layer.forward(&last, b * t_len);
            for (xi, vi) in x.iter_mut().zip(&velocity) {
                *xi = (*xi - vi * dt).clamp(lo, hi);
            }
            record(&mut trace, |t| {
                t.push("step_velocity", &[b, t_len, a], &velocity);
                t.push("step_x_after_clamp", &[b, t_len, a], &x);
            });
            for (r, req) in requests.iter().enumerate() {
                for (row, &keep) in req.past_mask.iter().enumerate() {
                    if keep {
                        let at = (r * t_len + row) * a;
                        x[at..at + a].copy_from_slice(&req.actions[row * a..(row + 1) * a]);
                    }
                }
            }
            record(&mut trace, |t| t.push("step_x_out", &[b, t_len, a], &x));
        }
        record(&mut trace, |t| {
            t.set("actions_final", vec![b, t_len, a], x.clone())
        });
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timesteps_follow_the_reference_range() {
        assert_eq!(
            timesteps(1000, 8),
            (125, vec![999, 874, 749, 624, 499, 374, 249, 124])
        );
        let (step, ts) = timesteps(1000, 10);
        assert_eq!((step, ts.len(), ts[9]), (100, 10, 99));
        // 1000 is not divisible by 7: floor(998 / 142) + 1 = 8 evaluations.
        assert_eq!(timesteps(1000, 7).1.len(), 8);
    }
}
