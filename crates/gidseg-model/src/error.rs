//! The one error type of training and prediction: candle, checkpoint, I/O, geometry and config errors.

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Checkpoint(#[from] crate::checkpoint::CheckpointError),
    #[error(transparent)]
    Io(#[from] gidseg_io::Error),
    #[error(transparent)]
    Geom(#[from] gidseg_geom::Error),
    #[error("{0}")]
    Config(String),
}
