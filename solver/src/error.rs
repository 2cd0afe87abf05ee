//! Errors of the solver. Each variant has a stable code (for logs and HTTP) and a
//! help text that tells the operator what to change.

/// Result alias of the solver.
pub type Result<T, E = SolverError> = std::result::Result<T, E>;

/// Everything the numerics can refuse.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SolverError {
    /// The RTE series of Eq. 4 diverges for `T <= 1`.
    #[error("optical depth T = {0} is not > 1: the RTE series (Eq. 4) diverges there")]
    DepthTooShallow(f64),
    /// A parameter out of its domain.
    #[error("invalid parameter: {0}")]
    InvalidParameter(String),
    /// Planes or matrices whose sizes do not agree.
    #[error("size mismatch: {0}")]
    SizeMismatch(String),
    /// Not enough measurements for what was asked.
    #[error("not enough data: {0}")]
    NotEnoughData(String),
    /// The computation was cancelled by the caller.
    #[error("cancelled")]
    Cancelled,
}

impl SolverError {
    /// A stable machine-readable code.
    pub fn code(&self) -> &'static str {
        match self {
            SolverError::DepthTooShallow(_) => "solver_depth_too_shallow",
            SolverError::InvalidParameter(_) => "solver_invalid_parameter",
            SolverError::SizeMismatch(_) => "solver_size_mismatch",
            SolverError::NotEnoughData(_) => "solver_not_enough_data",
            SolverError::Cancelled => "cancelled",
        }
    }

    /// What the operator can do about it.
    pub fn help(&self) -> &'static str {
        match self {
            SolverError::DepthTooShallow(_) => {
                "use candidate depths T > 1 (the default grid starts at 1.01)"
            }
            SolverError::InvalidParameter(_) => {
                "check the medium (q in [0,1), sigma > 0) and solve options"
            }
            SolverError::SizeMismatch(_) => {
                "all frames of a capture must have the manifest's width and height"
            }
            SolverError::NotEnoughData(_) => {
                "capture at least two phases per pitch and more pitches than layers"
            }
            SolverError::Cancelled => "the job was cancelled; run it again to finish",
        }
    }
}
