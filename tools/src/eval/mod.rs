//! Evaluation against LiDAR ground truth: the paper's metric table
//! (spec "Evaluation metrics"), see [`metrics`].

pub mod metrics;
pub mod table;
