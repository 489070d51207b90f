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

/// A raw output pointer shared by work items that write disjoint elements of one live
/// buffer (the ops' parallel writers).
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: only used by work items that write disjoint elements of one live buffer.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}
impl SendPtr {
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}
