//! Studies: a grid of (variant, training seed, training unit) cells, each trained and evaluated on
//! the same demos and the same evaluation scenes, aggregated into the paper's kind of table (success
//! per task, per group and on average, with 95% Wilson intervals over all episodes and the spread
//! across training seeds) beside the paper's own numbers.
//!
//! This module holds what needs no simulator: the plan file and its fingerprint (so a changed plan
//! that would invalidate finished cells is refused, naming the field), sharding (`I/N`, from the
//! flag or from SLURM / Kubernetes environment variables), the shard files `--merge` combines, the
//! report and its grouped bar chart. `fpv study` (src/bin/fpv/study.rs) runs the cells with
//! `train::train` and `eval::rollout::evaluate_jobs`.

pub mod chart;
pub mod merge;
pub mod plan;
pub mod report;
pub mod shard;

pub use plan::{Plan, ResolvedPlan};
pub use report::{CellResult, PaperNumbers, StudyReport};
pub use shard::Shard;

/// A stable 64-bit FNV-1a hash (shard files and run fingerprints must agree across processes and
/// machines, which `std`'s hasher does not promise).
pub fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Writes `text` to a temporary file next to `path`, then renames it (a reader never sees half a file).
pub fn write_atomic(path: &std::path::Path, text: &str) -> anyhow::Result<()> {
    use anyhow::Context;
    crate::fsio::atomic_write(path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    #[test]
    fn fnv1a_known_values() {
        // Reference values of 64-bit FNV-1a.
        assert_eq!(super::fnv1a(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(super::fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
    }
}
