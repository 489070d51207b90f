//! Tensor ops, grouped by kind. All return new tensors unless the name ends in `_`
//! (in place), as in PyTorch.

pub mod elementwise;
pub mod norm;
pub mod pool;
pub mod position;
pub mod reduce;
pub mod resize;
pub mod shape;
pub mod unfold;

pub use elementwise::*;
pub use norm::*;
pub use pool::*;
pub use position::*;
pub use reduce::*;
pub use resize::*;
pub use shape::*;
pub use unfold::*;
