//! The PowerBEV network, one module per stage as the paper names them.

pub mod efficientnet;
pub mod encoder;
pub mod layers;
pub mod lift_splat;
pub mod observe;
pub mod powerbev;
pub mod stconv;
pub mod warp;
