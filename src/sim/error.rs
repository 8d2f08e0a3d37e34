//! The simulator's error type and the train/eval split.

/// Which pool of kitchens and objects to draw from; eval styles/colours/instances never occur in train.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    /// Training kitchens and objects.
    Train,
    /// Held-out kitchens and objects.
    Eval,
}

impl std::str::FromStr for Split {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        match s {
            "train" => Ok(Split::Train),
            "eval" => Ok(Split::Eval),
            other => Err(SimError::UnknownSplit(other.to_string())),
        }
    }
}

impl std::fmt::Display for Split {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Split::Train => "train",
            Split::Eval => "eval",
        })
    }
}

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A task name that is not one of the 24.
    #[error("unknown task '{found}'; expected one of: {valid}")]
    UnknownTask {
        /// The name given.
        found: String,
        /// Comma-separated valid names.
        valid: String,
    },
    /// A task group that does not exist.
    #[error("unknown task group '{found}'; expected one of: {valid}")]
    UnknownGroup {
        /// The group given.
        found: String,
        /// Comma-separated valid groups.
        valid: String,
    },
    /// A split other than train/eval.
    #[error("unknown split '{0}'; expected 'train' or 'eval'")]
    UnknownSplit(String),
    /// MuJoCo rejected the generated model, or a named element is missing.
    #[error("MuJoCo model error: {0}")]
    Model(String),
    /// A state vector of the wrong length.
    #[error("state vector has {found} values; this model expects {expected}")]
    State {
        /// Expected length.
        expected: usize,
        /// Given length.
        found: usize,
    },
}
