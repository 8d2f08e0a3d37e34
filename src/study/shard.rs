//! `--shard I/N`: which share of the cells (study), tasks (collect) or episodes (eval) a process
//! runs. Item j belongs to shard `j % N`, so every shard gets an even share and the items' seeds
//! do not depend on the split.

use anyhow::{anyhow, bail, Context, Result};
use std::str::FromStr;

/// Shard `index` of `count` (0-based).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    /// This shard, `0..count`.
    pub index: usize,
    /// How many shards there are.
    pub count: usize,
}

impl Shard {
    /// The whole job in one shard.
    pub const ALL: Shard = Shard { index: 0, count: 1 };

    /// Whether item `j` (in the canonical order) is this shard's.
    pub fn owns(&self, j: usize) -> bool {
        j % self.count == self.index
    }

    /// `shard-I-of-N`, the stem of this shard's result file.
    pub fn file_stem(&self) -> String {
        format!("shard-{}-of-{}", self.index, self.count)
    }

    /// Reads `--shard`: `I/N`, or `env` (what a bare `--shard` means) to take it from the
    /// scheduler: SLURM array jobs (`SLURM_ARRAY_TASK_ID` - `SLURM_ARRAY_TASK_MIN` of
    /// `SLURM_ARRAY_TASK_COUNT`) or Kubernetes Indexed Jobs (`JOB_COMPLETION_INDEX` of
    /// `FPV_SHARD_COUNT`, which the Job sets to its `completions`).
    pub fn from_arg(arg: &str) -> Result<Shard> {
        if arg == "env" || arg == "auto" {
            return Shard::from_env(&|k| std::env::var(k).ok());
        }
        arg.parse()
    }

    /// [`Shard::from_arg`]`("env")` with the environment given by `get`.
    pub fn from_env(get: &dyn Fn(&str) -> Option<String>) -> Result<Shard> {
        let num = |k: &str| -> Result<Option<usize>> {
            match get(k) {
                None => Ok(None),
                Some(v) => v.trim().parse::<usize>().map(Some).map_err(|_| anyhow!("{k}={v:?} is not a non-negative integer")),
            }
        };
        if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let count = num("SLURM_ARRAY_TASK_COUNT")?.ok_or_else(|| anyhow!("SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not"))?;
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let max = num("SLURM_ARRAY_TASK_MAX")?;
            if let Some(max) = max {
                if max + 1 - min != count {
                    bail!(
                        "the SLURM array {min}-{max} has gaps or a step (SLURM_ARRAY_TASK_COUNT={count}); submit a contiguous --array=0-{} so that every shard runs",
                        count - 1
                    );
                }
            }
            return Shard::new(id.checked_sub(min).ok_or_else(|| anyhow!("SLURM_ARRAY_TASK_ID {id} < SLURM_ARRAY_TASK_MIN {min}"))?, count)
                .context("from SLURM_ARRAY_TASK_ID / SLURM_ARRAY_TASK_COUNT");
        }
        if let Some(i) = num("JOB_COMPLETION_INDEX")? {
            let count = num("FPV_SHARD_COUNT")?.ok_or_else(|| {
                anyhow!("JOB_COMPLETION_INDEX is set but FPV_SHARD_COUNT is not; set it to the Job's `completions` (deploy/k8s/study-job.yaml does)")
            })?;
            return Shard::new(i, count).context("from JOB_COMPLETION_INDEX / FPV_SHARD_COUNT");
        }
        bail!("--shard env: none of SLURM_ARRAY_TASK_ID or JOB_COMPLETION_INDEX is set; give --shard I/N")
    }

    /// Checks `index < count` and `count >= 1`.
    pub fn new(index: usize, count: usize) -> Result<Shard> {
        if count == 0 {
            bail!("shard count must be at least 1, found 0");
        }
        if index >= count {
            bail!("shard index {index} is not below the count {count} (shards are 0-based: 0/{count} .. {}/{count})", count - 1);
        }
        Ok(Shard { index, count })
    }
}

impl FromStr for Shard {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Shard> {
        let (i, n) = s.split_once('/').ok_or_else(|| anyhow!("--shard: expected I/N (e.g. 0/4) or `env`, found {s:?}"))?;
        let p = |x: &str| x.trim().parse::<usize>().map_err(|_| anyhow!("--shard: expected I/N with non-negative integers, found {s:?}"));
        Shard::new(p(i)?, p(n)?)
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(pairs: &[(&str, &str)]) -> Result<Shard> {
        let m: HashMap<String, String> = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        Shard::from_env(&|k| m.get(k).cloned())
    }

    #[test]
    fn parses_flags_and_schedulers() {
        assert_eq!("1/4".parse::<Shard>().unwrap(), Shard { index: 1, count: 4 });
        assert!("4/4".parse::<Shard>().unwrap_err().to_string().contains("not below"));
        assert!("x".parse::<Shard>().unwrap_err().to_string().contains("I/N"));
        assert_eq!(env(&[("SLURM_ARRAY_TASK_ID", "2"), ("SLURM_ARRAY_TASK_COUNT", "3")]).unwrap(), Shard { index: 2, count: 3 });
        let s = env(&[("SLURM_ARRAY_TASK_ID", "3"), ("SLURM_ARRAY_TASK_COUNT", "3"), ("SLURM_ARRAY_TASK_MIN", "1"), ("SLURM_ARRAY_TASK_MAX", "3")]).unwrap();
        assert_eq!(s, Shard { index: 2, count: 3 });
        let e = env(&[("SLURM_ARRAY_TASK_ID", "0"), ("SLURM_ARRAY_TASK_COUNT", "2"), ("SLURM_ARRAY_TASK_MIN", "0"), ("SLURM_ARRAY_TASK_MAX", "4")]).unwrap_err();
        assert!(e.to_string().contains("gaps"), "{e}");
        assert_eq!(env(&[("JOB_COMPLETION_INDEX", "1"), ("FPV_SHARD_COUNT", "5")]).unwrap(), Shard { index: 1, count: 5 });
        assert!(env(&[("JOB_COMPLETION_INDEX", "1")]).unwrap_err().to_string().contains("FPV_SHARD_COUNT"));
        assert!(env(&[]).unwrap_err().to_string().contains("I/N"));
        // Every item belongs to exactly one shard.
        let shards: Vec<Shard> = (0..3).map(|i| Shard::new(i, 3).unwrap()).collect();
        for j in 0..10 {
            assert_eq!(shards.iter().filter(|s| s.owns(j)).count(), 1);
        }
    }
}
