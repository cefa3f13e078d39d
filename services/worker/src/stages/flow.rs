//! The flow stage: conditioning, proprioception and past actions → an action chunk.
//!
//! In, per item (f32 on the wire, bf16/f16 accepted; every value finite):
//! - `conditioning` `[k · llm_dim]`, the llm stage's output;
//! - `proprio` `[past + 1, P]`, normalised, oldest first;
//! - `past_actions` `[past, A]`, normalised, oldest first;
//! - optional `past_mask` `[past]` bool (absent: every past action is valid);
//! - optional `noise` `[T, A]`, the sampler's initial noise; when absent the item's `noise_seed`
//!   draws it with [`gaussian_noise`]`(seed, T · A)`, and an item with neither is refused.
//!
//! Out, per item: `actions` `[T, A]` f32, `T = past + 1 + future`, past rows included.
//!
//! The runtime's sampler wants the whole window: the action window is the past actions followed
//! by zero rows (ignored: only masked-in rows are read), and its mask is `past_mask` followed by
//! `false` for the present and future rows. [`ActionHead::sample`] then runs every item of the
//! batch through each Euler step together (shared/spec/foundry-vla.md §2).

use vla_mesh_protocol::messages::tensor_names::{
    ACTIONS, CONDITIONING, NOISE, PAST_ACTIONS, PAST_MASK, PROPRIO,
};
use vla_mesh_protocol::{BatchItem, Stage as StageKind, WireTensor};
use vla_runtime::models::foundry_vla::{
    ActionHead, FlowInput as RuntimeFlowInput, FoundryVlaConfig,
};
use vla_runtime::noise::gaussian_noise;

use vla_runtime::precision::{KernelKind, Precision};

use super::{
    booleans, compute_error, expect_shape, finite_f32, invalid, load_foundry, output_f32,
    ItemTensors, Stage,
};
use crate::{WorkerConfig, WorkerError};

/// The loaded action head and its sampler settings.
pub struct Flow {
    cfg: FoundryVlaConfig,
    head: ActionHead,
    steps: usize,
}

/// One item's checked sampler inputs, already laid out as the runtime wants them.
#[derive(Debug)]
pub struct FlowInput {
    conditioning: Vec<f32>,
    proprio: Vec<f32>,
    /// `[T, A]`: past actions, then zeros.
    actions: Vec<f32>,
    /// `[T]`: the past mask, then false.
    past_mask: Vec<bool>,
    /// `[T, A]`.
    noise: Vec<f32>,
}

impl Stage for Flow {
    const KIND: StageKind = StageKind::Flow;
    const ACCEPTS: &'static str =
        "`conditioning`, `proprio`, `past_actions`, optional `past_mask` and optional `noise`";
    type Input = FlowInput;

    fn load(config: &WorkerConfig) -> Result<Self, WorkerError> {
        let (cfg, head) = load_foundry(config, |cfg, root| ActionHead::load(root, cfg))?;
        let steps = config.flow_steps;
        if steps == 0 || steps >= cfg.num_timesteps {
            return Err(WorkerError::InvalidConfig {
                field: "flow_steps",
                message: format!(
                    "must be in 1..{} (the model's training timesteps), got {steps}",
                    cfg.num_timesteps
                ),
            });
        }
        Ok(Flow { cfg, head, steps })
    }

    fn describe(&self) -> String {
        let c = &self.cfg;
        format!(
            "conditioning of width {} + proprio [{}, {}] + past actions [{}, {}] → actions [{}, {}] \
             in {} flow steps",
            c.cond_dim(),
            c.proprio_steps(),
            c.proprio_dim,
            c.past,
            c.action_dim,
            c.horizon(),
            c.action_dim,
            self.steps
        )
    }

    fn precision(&self) -> Precision {
        self.head.precision()
    }

    fn kernel(&self) -> Option<KernelKind> {
        self.head.kernel()
    }

    fn validate(&self, item: &BatchItem, mut t: ItemTensors) -> Result<FlowInput, WorkerError> {
        let index = t.item();
        let c = &self.cfg;
        let (horizon, a) = (c.horizon(), c.action_dim);
        let cond = t.required(CONDITIONING)?;
        let proprio = t.required(PROPRIO)?;
        let past_actions = t.required(PAST_ACTIONS)?;
        let mask = t.optional(PAST_MASK);
        let noise = t.optional(NOISE);
        t.finish::<Self>()?;

        expect_shape(index, &cond, &[c.cond_dim()])?;
        expect_shape(index, &proprio, &[c.proprio_steps(), c.proprio_dim])?;
        expect_shape(index, &past_actions, &[c.past, a])?;
        let mut past_mask = match &mask {
            Some(mask) => {
                expect_shape(index, mask, &[c.past])?;
                booleans(index, mask)?
            }
            None => vec![true; c.past],
        };
        past_mask.resize(horizon, false);
        let noise = match (&noise, item.noise_seed) {
            (Some(noise), _) => {
                expect_shape(index, noise, &[horizon, a])?;
                finite_f32(index, noise)?
            }
            (None, Some(seed)) => gaussian_noise(seed, horizon * a),
            (None, None) => {
                return Err(invalid(
                    index,
                    NOISE,
                    "missing, and the item has no noise_seed to draw it from",
                ))
            }
        };
        let mut actions = finite_f32(index, &past_actions)?;
        actions.resize(horizon * a, 0.0);
        Ok(FlowInput {
            conditioning: finite_f32(index, &cond)?,
            proprio: finite_f32(index, &proprio)?,
            actions,
            past_mask,
            noise,
        })
    }

    fn item_flop(&self, _: &FlowInput) -> f64 {
        self.cfg.flow_work(1, self.steps).flops()
    }

    fn compute(&self, inputs: &[FlowInput]) -> Result<Vec<Vec<WireTensor>>, WorkerError> {
        let requests: Vec<RuntimeFlowInput> = inputs
            .iter()
            .map(|i| RuntimeFlowInput {
                conditioning: &i.conditioning,
                proprio: &i.proprio,
                actions: &i.actions,
                past_mask: &i.past_mask,
                noise: &i.noise,
            })
            .collect();
        let actions = self
            .head
            .sample(&requests, self.steps, None)
            .map_err(|err| compute_error(Self::KIND, err))?;
        let (horizon, a) = (self.cfg.horizon(), self.cfg.action_dim);
        if actions.len() != inputs.len() * horizon * a {
            return Err(WorkerError::Internal(format!(
                "action head returned {} values, expected {} × {horizon} × {a}",
                actions.len(),
                inputs.len()
            )));
        }
        // chunks_exact(0) panics; a zero width yields no chunks, which compute_isolated reports.
        actions
            .chunks_exact((horizon * a).max(1))
            .map(|chunk| Ok(vec![output_f32(ACTIONS, vec![horizon, a], chunk)?]))
            .collect()
    }
}
