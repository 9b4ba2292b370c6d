//! OpenDSS scripts, read into objects and their properties in the order the
//! script gives them, each with the file and line it came from. What the
//! properties mean is [`super::feeder`]'s business; this module knows only
//! the language:
//!
//! - comments `!` and `//`; `~` (or `more`) continues the last object;
//! - `New class.name k=v …` (or `New object=class.name …`), `Edit`, and
//!   `class.name.property=value` as a one-property edit;
//! - `Redirect`/`Compile` with paths relative to the current file (a
//!   missing target is an error at the line that names it);
//! - `Set k=v` (also `Set VoltageBases=[…]`), `Clear`;
//! - `Open class.name [terminal]` and `Close …`, as the property `open=yes`/`no`;
//! - `BatchEdit class.pattern k=v …`, an edit of every object of the class
//!   defined so far whose name the pattern matches (OpenDSS's regular
//!   expressions, searched anywhere in the name: literals, `.`, `*`, `+`,
//!   `?`, `^` and `$`; other syntax is an error at its line);
//! - values in `[…]`, `(…)`, `{…}`, `"…"` or `'…'`; a group holding reverse
//!   Polish arithmetic, as OpenDSS allows, is evaluated;
//! - positional values (`R1=1 1 1 1` sets r1, x1, r0 and x0) and abbreviated
//!   property names, in OpenDSS's property order for each class.
//!
//! Commands that do not change the network (`Solve`, `CalcVoltageBases`,
//! `BusCoords`, `Show`, `Plot`, …) are accepted and noted once each. Those
//! that would change it and are not read (`AllocateLoads`, `Disable`,
//! `Reduce`, …) are an error at their line, never silently skipped.

mod props;
mod read;
#[cfg(test)]
mod tests;
mod values;

pub use values::{matrix, number, numbers, resolve_like, words};
pub(crate) use values::{num, unit_length, yes};

use std::path::Path;

use crate::{Error, Result};
use read::State;

/// Where something was written.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Span {
    pub file: String,
    pub line: usize,
}

impl std::fmt::Display for Span {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}:{}", self.file, self.line)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct Prop {
    /// Lower case.
    pub key: String,
    pub value: String,
    pub at: Span,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    /// Lower case: `line`, `transformer`, `vsource`, …
    pub class: String,
    /// Lower case.
    pub name: String,
    pub props: Vec<Prop>,
    pub at: Span,
}

impl Object {
    /// The last value given for `key`, with where.
    pub fn get(&self, key: &str) -> Option<&Prop> {
        self.props.iter().rev().find(|p| p.key == key)
    }
}

/// A script after every redirect has been followed.
#[derive(Clone, Debug, Default)]
pub struct Script {
    pub objects: Vec<Object>,
    /// `Set` options, lower-case keys, in order.
    pub options: Vec<Prop>,
    /// Commands and things read but without effect on the network, once each.
    pub notes: Vec<String>,
}

impl Script {
    pub fn load(path: &Path) -> Result<Self> {
        let mut s = Script::default();
        let mut state = State::default();
        s.read_file(path, None, &mut state)?;
        Ok(s)
    }

    /// Parses `text` as if read from `file` (redirects are relative to `dir`).
    pub fn parse(text: &str, file: &str, dir: &Path) -> Result<Self> {
        let mut s = Script::default();
        let mut state = State::default();
        s.read_text(text, file, dir, &mut state)?;
        Ok(s)
    }

    pub fn find(&self, class: &str, name: &str) -> Option<&Object> {
        self.objects.iter().find(|o| o.class == class && o.name == name)
    }

    pub fn option(&self, key: &str) -> Option<&Prop> {
        self.options.iter().rev().find(|p| p.key == key)
    }
}

/// An error at `at`: the file and line a power engineer looks up.
pub(crate) fn err(at: &Span, reason: String) -> Error {
    Error::Parse { file: at.file.clone(), line: at.line, reason }
}
