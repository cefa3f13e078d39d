//! Embedding tables: `row(id) = table[id]`, a lookup, never a product.
//!
//! Shapes: the table is `[rows, dim]`; a lookup appends one `[dim]` row of f32 to the caller's
//! buffer. Torch's autocast leaves `nn.Embedding` in the weight's own dtype, so a lookup is
//! exact in both precisions. The only choice here is storage: when a model is loaded in
//! [`Precision::Bf16`] from a checkpoint that stores the table in bf16, the rows are kept as
//! bf16 and widened on lookup (exact: every bf16 value is an f32), which halves the largest
//! single tensor of Foundry-VLA (the LLM's 49 280 × 2 048 table: 202 MB instead of 404 MB).
//! Tables stored in f32 stay f32, whatever the precision, so no lookup ever rounds.

use half::bf16;
use safetensors::Dtype;

use crate::precision::Precision;
use crate::weights::Weights;
use crate::Result;

#[derive(Clone, Debug)]
enum Table {
    F32(Vec<f32>),
    Bf16(Vec<bf16>),
}

/// A `[rows, dim]` lookup table.
#[derive(Clone, Debug)]
pub struct Embedding {
    table: Table,
    rows: usize,
    dim: usize,
}

impl Embedding {
    /// Loads `name` (`[rows, dim]`) from `vb`; bf16 storage is kept as is in bf16 precision.
    pub fn load(vb: &Weights, name: &str, rows: usize, dim: usize) -> Result<Self> {
        let shape = [rows, dim];
        let table = if vb.precision() == Precision::Bf16 && vb.dtype(name)? == Dtype::BF16 {
            Table::Bf16(vb.get_bf16(name, &shape)?)
        } else {
            Table::F32(vb.get(name, &shape)?)
        };
        Ok(Embedding { table, rows, dim })
    }

    /// A table from f32 values `[rows, dim]` (tests, initialisation).
    pub fn from_f32(values: Vec<f32>, rows: usize, dim: usize) -> Self {
        assert_eq!(values.len(), rows * dim, "embedding size");
        Embedding {
            table: Table::F32(values),
            rows,
            dim,
        }
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Width of a row.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Bytes the table holds.
    pub fn bytes(&self) -> usize {
        match &self.table {
            Table::F32(v) => v.len() * 4,
            Table::Bf16(v) => v.len() * 2,
        }
    }

    /// Appends row `id` to `out` as f32; returns false (appending nothing) when `id` is out of
    /// range, which callers have already ruled out for validated inputs.
    pub fn push_row(&self, id: usize, out: &mut Vec<f32>) -> bool {
        if id >= self.rows {
            return false;
        }
        let range = id * self.dim..(id + 1) * self.dim;
        match &self.table {
            Table::F32(v) => out.extend_from_slice(&v[range]),
            Table::Bf16(v) => out.extend(v[range].iter().map(|x| x.to_f32())),
        }
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::weights::{write_safetensors, NamedTensor, StoreAs, WeightFile};

    #[test]
    fn bf16_storage_is_kept_in_bf16_precision_and_lookups_are_exact() {
        let dir = std::env::temp_dir().join(format!("vla-embedding-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("e.safetensors");
        let values: Vec<f32> = (0..12).map(|i| i as f32 * 0.375 - 2.0).collect();
        let tensors = vec![NamedTensor::f32("table", vec![4, 3], values.clone())];
        write_safetensors(&path, &tensors, StoreAs::Bf16).unwrap();
        let file = WeightFile::open(&path).unwrap();
        let f32_view = file.weights().unwrap();
        let bf16_view = file.weights_with(Precision::Bf16).unwrap();
        let wide = Embedding::load(&f32_view, "table", 4, 3).unwrap();
        let narrow = Embedding::load(&bf16_view, "table", 4, 3).unwrap();
        assert_eq!((wide.bytes(), narrow.bytes()), (48, 24));
        for id in 0..4 {
            let (mut a, mut b) = (Vec::new(), Vec::new());
            assert!(wide.push_row(id, &mut a) && narrow.push_row(id, &mut b));
            assert_eq!(a, b);
            assert_eq!(a, values[id * 3..id * 3 + 3]);
        }
        let mut none = Vec::new();
        assert!(!narrow.push_row(4, &mut none));
        assert!(none.is_empty());
        std::fs::remove_dir_all(&dir).ok();
    }
}
