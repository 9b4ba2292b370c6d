//! One flat vector of parameters per model, with a layout naming each tensor.
//!
//! A flat vector makes serialising, broadcasting and checkpointing a model a
//! single `memcpy`, and lets Adam run one tight loop over every parameter.

use std::ops::Range;

use serde::{Deserialize, Serialize};

use crate::num::Real;
use crate::{Error, Result};

/// Name, shape and position of one tensor inside a flat parameter vector.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TensorInfo {
    pub name: String,
    pub shape: Vec<usize>,
    pub offset: usize,
}

impl TensorInfo {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn range(&self) -> Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// The ordered list of tensors of a model.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Layout {
    tensors: Vec<TensorInfo>,
    len: usize,
}

impl Layout {
    /// Total number of scalars.
    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn tensors(&self) -> &[TensorInfo] {
        &self.tensors
    }

    pub fn get(&self, name: &str) -> Option<&TensorInfo> {
        self.tensors.iter().find(|t| t.name == name)
    }

    fn push(&mut self, name: String, shape: Vec<usize>) -> Range<usize> {
        let info = TensorInfo { name, shape, offset: self.len };
        let r = info.range();
        self.len = r.end;
        self.tensors.push(info);
        r
    }
}

/// Values and gradients of a model, both flat and laid out alike.
#[derive(Clone, Debug, Default)]
pub struct Params<T> {
    pub values: Vec<T>,
    pub grads: Vec<T>,
    layout: Layout,
}

impl<T: Real> Params<T> {
    pub fn new() -> Self {
        Self { values: Vec::new(), grads: Vec::new(), layout: Layout::default() }
    }

    /// Reserves a zero-initialised tensor and returns its range.
    pub fn alloc(&mut self, name: impl Into<String>, shape: &[usize]) -> Range<usize> {
        let name = name.into();
        assert!(self.layout.get(&name).is_none(), "duplicate tensor name {name}");
        let r = self.layout.push(name, shape.to_vec());
        self.values.resize(r.end, T::zero());
        self.grads.resize(r.end, T::zero());
        r
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    pub fn len(&self) -> usize {
        self.values.len()
    }

    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    pub fn zero_grad(&mut self) {
        self.grads.fill(T::zero());
    }

    /// Replaces the values from a blob with the same layout.
    pub fn load(&mut self, layout: &Layout, values: &[T]) -> Result<()> {
        if *layout != self.layout {
            return Err(Error::Layout(format!(
                "expected {} tensors / {} scalars, got {} tensors / {} scalars",
                self.layout.tensors.len(),
                self.layout.len,
                layout.tensors.len(),
                layout.len
            )));
        }
        if values.len() != self.values.len() {
            return Err(Error::shape("parameter blob", self.values.len(), values.len()));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(Error::Layout(format!("parameter {i} is not finite")));
        }
        self.values.copy_from_slice(values);
        Ok(())
    }
}

/// One model's parameters with their layout: what a weights message, a checkpoint and an
/// intrinsic module's state carry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Blob {
    pub layout: Layout,
    pub values: Vec<f32>,
}

impl Blob {
    pub fn validate(&self, name: &str) -> Result<(), String> {
        if self.values.len() != self.layout.len() {
            return Err(format!("blob {name}: {} values for a layout of {}", self.values.len(), self.layout.len()));
        }
        match self.values.iter().position(|v| !v.is_finite()) {
            Some(i) => Err(format!("blob {name}: value {i} is not finite")),
            None => Ok(()),
        }
    }
}
