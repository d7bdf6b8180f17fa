//! Sparse voxel machinery: serialization codes and orders, the coordinate
//! hash table, kernel maps and submanifold convolution.

pub mod coord_table;
pub mod kernel_map;
pub mod serialize;
pub mod subm_conv;

pub use serialize::Order;
