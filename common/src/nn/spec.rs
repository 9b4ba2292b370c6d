//! A network's structure by tensor name, for a reader outside the project
//! (`learner export`): which tensors make each layer and which activation
//! follows it, so that the forward pass can be rebuilt from the names alone.

use serde::Serialize;

use super::{Activation, Layout, Mlp, SlotNet, SlotShape};

/// An MLP: `x ← act(x Wᵀ + b)` for each `(weight, bias)` in order; `hidden`
/// after every layer but the last, `output` after the last.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct MlpSpec {
    pub layers: Vec<(String, String)>,
    pub hidden: Activation,
    pub output: Activation,
}

/// A network of either kind, as [`SlotNet`] and [`Mlp`] compute them.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum NetSpec {
    Mlp(MlpSpec),
    /// Each slot's block through `encoder`; their mean and the tail through
    /// `summary`; `out` on the summary; with a `head`, each slot's code and
    /// the summary through it give that slot's verbs' scores, which come first.
    Slots {
        shape: SlotShape,
        encoder: MlpSpec,
        summary: MlpSpec,
        head: Option<MlpSpec>,
        out: MlpSpec,
    },
}

fn name_at(layout: &Layout, offset: usize) -> String {
    let t = layout.tensors().iter().find(|t| t.offset == offset);
    t.map(|t| t.name.clone()).expect("a layer's tensor is in its model's layout")
}

impl Mlp {
    pub fn spec(&self, layout: &Layout) -> MlpSpec {
        let names =
            |l: &super::Linear| (name_at(layout, l.weight_range().start), name_at(layout, l.bias_range().start));
        MlpSpec { layers: self.layers().iter().map(names).collect(), hidden: self.hidden, output: self.output }
    }
}

impl SlotNet {
    pub fn spec(&self, layout: &Layout) -> NetSpec {
        NetSpec::Slots {
            shape: self.shape,
            encoder: self.encoder.spec(layout),
            summary: self.summary.spec(layout),
            head: self.head.as_ref().map(|h| h.spec(layout)),
            out: self.out.spec(layout),
        }
    }
}
