//! Optional capture of intermediates, under the golden fixtures' tensor names.
//!
//! Parity with the reference is checked on every intermediate, not only the final actions,
//! because several plausible porting mistakes hide under the tolerance at the output (see
//! shared/golden/README.md, "Mutation sensitivity"). A forward pass given `Some(&mut Trace)`
//! records what it computes; given `None` it records nothing and takes the fast serving path.
//!
//! Tensors that the reference stacks over layers or sampler steps (`vit_block_outputs`,
//! `step_velocity`, ...) are recorded one slice at a time with [`Trace::push`], which grows the
//! leading dimension.

pub use crate::weights::{NamedTensor as TracedTensor, TensorData as TraceData};

/// A set of recorded intermediates, in recording order.
#[derive(Default, Debug)]
pub struct Trace {
    tensors: Vec<TracedTensor>,
}

impl Trace {
    /// An empty trace.
    pub fn new() -> Self {
        Self::default()
    }

    /// Records a whole tensor (replacing any earlier one of that name).
    pub fn set(&mut self, name: &str, shape: Vec<usize>, data: Vec<f32>) {
        self.set_data(name, shape, TraceData::F32(data));
    }

    /// Records a whole integer tensor.
    pub fn set_i64(&mut self, name: &str, shape: Vec<usize>, data: Vec<i64>) {
        self.set_data(name, shape, TraceData::I64(data));
    }

    fn set_data(&mut self, name: &str, shape: Vec<usize>, data: TraceData) {
        self.tensors.retain(|t| t.name != name);
        self.tensors.push(TracedTensor {
            name: name.to_owned(),
            shape,
            data,
        });
    }

    /// Appends one slice of shape `inner` to the stacked tensor `name` (leading dim grows).
    pub fn push(&mut self, name: &str, inner: &[usize], data: &[f32]) {
        if let Some(t) = self.tensors.iter_mut().find(|t| t.name == name) {
            if let TraceData::F32(values) = &mut t.data {
                if t.shape[1..] == *inner {
                    values.extend_from_slice(data);
                    t.shape[0] += 1;
                    return;
                }
            }
        }
        let mut shape = vec![1];
        shape.extend_from_slice(inner);
        self.set(name, shape, data.to_vec());
    }

    /// The tensor recorded as `name`.
    pub fn get(&self, name: &str) -> Option<&TracedTensor> {
        self.tensors.iter().find(|t| t.name == name)
    }

    /// All recorded tensors.
    pub fn tensors(&self) -> &[TracedTensor] {
        &self.tensors
    }
}

/// Records into `trace` when there is one; a no-op otherwise.
pub(crate) fn record(trace: &mut Option<&mut Trace>, f: impl FnOnce(&mut Trace)) {
    if let Some(t) = trace.as_deref_mut() {
        f(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn push_stacks_slices_along_a_new_leading_dimension() {
        let mut trace = Trace::new();
        trace.push("x", &[2], &[1.0, 2.0]);
        trace.push("x", &[2], &[3.0, 4.0]);
        let x = trace.get("x").unwrap();
        assert_eq!(x.shape, vec![2, 2]);
        assert_eq!(x.data, TraceData::F32(vec![1.0, 2.0, 3.0, 4.0]));
    }
}
