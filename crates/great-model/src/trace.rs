//! Optional capture of named intermediate tensors, for tests that compare a forward pass
//! block by block with the torch reference (names follow the reference's INDEX.txt).

use great_tensor::Tensor;
use std::collections::BTreeMap;

/// Collects named intermediates when enabled; costs nothing but a branch when off.
#[derive(Debug, Default)]
pub struct Trace {
    enabled: bool,
    tensors: BTreeMap<String, Tensor>,
}

impl Trace {
    pub fn off() -> Self {
        Self::default()
    }

    pub fn on() -> Self {
        Self {
            enabled: true,
            tensors: BTreeMap::new(),
        }
    }

    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Records a copy of `t` under `name` (only when enabled).
    pub fn put(&mut self, name: impl Into<String>, t: &Tensor) {
        if self.enabled {
            self.tensors.insert(name.into(), t.clone());
        }
    }

    /// Records `t` built lazily (only when enabled).
    pub fn put_with(&mut self, name: impl Into<String>, f: impl FnOnce() -> Option<Tensor>) {
        if self.enabled {
            if let Some(t) = f() {
                self.tensors.insert(name.into(), t);
            }
        }
    }

    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    pub fn into_map(self) -> BTreeMap<String, Tensor> {
        self.tensors
    }
}
