//! Neural-network building blocks on row-major `[points x channels]` f32
//! matrices: linear layers, LayerNorm / BatchNorm (eval), exact GELU,
//! serialized attention, serialized pooling and unpooling.

pub mod activation;
pub mod attention;
pub mod linear;
pub mod norm;
pub mod pooling;
