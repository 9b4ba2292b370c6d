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

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use crate::{Error, Result};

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

    fn read_file(&mut self, path: &Path, from: Option<&Span>, state: &mut State) -> Result<()> {
        let text = std::fs::read_to_string(path).map_err(|e| match from {
            Some(at) => Error::Parse {
                file: at.file.clone(),
                line: at.line,
                reason: format!("cannot read redirect target {}: {e}", path.display()),
            },
            None => Error::Io { path: path.display().to_string(), source: e },
        })?;
        state.depth += 1;
        if state.depth > 32 {
            let at = from.cloned().unwrap_or(Span { file: path.display().to_string(), line: 0 });
            return Err(parse_err(&at, "redirects nest more than 32 deep (a cycle?)".into()));
        }
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        self.read_text(&text, &path.display().to_string(), &dir, state)?;
        state.depth -= 1;
        Ok(())
    }

    fn read_text(&mut self, text: &str, file: &str, dir: &Path, state: &mut State) -> Result<()> {
        let mut block_comment = false;
        for (i, raw) in text.lines().enumerate() {
            let at = Span { file: file.to_string(), line: i + 1 };
            let mut line = raw.trim();
            if block_comment {
                match line.find("*/") {
                    Some(p) => {
                        block_comment = false;
                        line = line[p + 2..].trim();
                    }
                    None => continue,
                }
            }
            if line.starts_with("/*") {
                block_comment = !line.contains("*/");
                continue;
            }
            let line = strip_comment(line).trim();
            if line.is_empty() {
                continue;
            }
            let tokens = tokenize(line, &at)?;
            let Some((head, rest)) = tokens.split_first() else { continue };
            let verb = match &head.key {
                Some(k) if k.contains('.') => k.clone(),
                _ => head.text.to_ascii_lowercase(),
            };
            match verb.as_str() {
                "~" | "more" | "m" => {
                    let Some(obj) = state.last.and_then(|k| self.objects.get_mut(k)) else {
                        return Err(parse_err(&at, "`~` continues nothing: no object has been defined yet".into()));
                    };
                    push_props(obj, rest, &at);
                }
                "new" | "edit" => {
                    let (target, rest) = match rest.split_first() {
                        Some((t, r)) if t.key.as_deref() == Some("object") || t.key.is_none() => (t.text.clone(), r),
                        _ => return Err(parse_err(&at, format!("`{verb}` needs class.name"))),
                    };
                    let (class, name) = split_target(&target, &at)?;
                    let k = match (verb.as_str(), state.index.get(&(class.clone(), name.clone())).copied()) {
                        ("edit", None) => return Err(parse_err(&at, format!("`Edit {class}.{name}`: no such object"))),
                        (_, Some(k)) => {
                            // OpenDSS redefines an existing object with `New`; keep the old properties
                            // only for `Edit`.
                            if verb == "new" {
                                self.objects[k].props.clear();
                                self.objects[k].at = at.clone();
                            }
                            k
                        }
                        ("new", None) => {
                            state.index.insert((class.clone(), name.clone()), self.objects.len());
                            self.objects.push(Object { class, name, props: Vec::new(), at: at.clone() });
                            self.objects.len() - 1
                        }
                        _ => unreachable!(),
                    };
                    if verb == "new" && self.objects[k].class == "line" {
                        // A line takes the earth model in force when it is created (OpenDSS's
                        // DefaultEarthModel); a later `Set EarthModel` leaves it alone.
                        if let Some(p) = self.option("earthmodel").cloned() {
                            self.objects[k].props.push(Prop { key: "earthmodel".into(), ..p });
                        }
                    }
                    state.last = Some(k);
                    push_props(&mut self.objects[k], rest, &at);
                }
                "redirect" | "compile" => {
                    let Some(target) = rest.first() else {
                        return Err(parse_err(&at, format!("`{verb}` needs a file name")));
                    };
                    let path = dir.join(target.text.trim());
                    // `~` after a redirect continues the last object defined, wherever it was.
                    self.read_file(&path, Some(&at), state)?;
                }
                "set" => {
                    for t in rest {
                        let Some(key) = &t.key else {
                            return Err(parse_err(&at, format!("`Set {}`: expected option=value", t.text)));
                        };
                        self.options.push(Prop { key: key.clone(), value: t.text.clone(), at: at.clone() });
                    }
                }
                "open" | "close" => {
                    // `Open Line.sw1 1`: OpenDSS opens a terminal; its buses stay, no current flows.
                    let Some(target) = rest.first() else {
                        return Err(parse_err(&at, format!("`{verb}` needs class.name")));
                    };
                    let (class, name) = split_target(&target.text, &at)?;
                    let Some(&k) = state.index.get(&(class, name)) else {
                        return Err(parse_err(&at, format!("`{verb} {}`: no such object", target.text)));
                    };
                    let value = if verb == "open" { "yes" } else { "no" };
                    self.objects[k].props.push(Prop { key: "open".into(), value: value.into(), at: at.clone() });
                }
                "batchedit" => {
                    let Some((target, rest)) = rest.split_first().filter(|(t, _)| t.key.is_none()) else {
                        return Err(parse_err(&at, "`BatchEdit` needs class.pattern".into()));
                    };
                    let (class, pattern) = split_target(&target.text, &at)?;
                    let matcher = Pattern::new(&pattern, &at)?;
                    for obj in self.objects.iter_mut().filter(|o| o.class == class && matcher.is_match(&o.name)) {
                        push_props(obj, rest, &at);
                    }
                }
                "allocateloads" | "disable" | "enable" | "reduce" | "rotate" | "makebuslist" | "remove"
                | "setkvbase" | "setloadandgenkv" | "interpolate" | "relcalc" | "capacity" => {
                    return Err(parse_err(
                        &at,
                        format!("`{}` changes the network and is not supported; edit the objects instead", head.text),
                    ));
                }
                "clear" | "clearall" => {
                    *self = Script::default();
                    state.last = None;
                    state.index.clear();
                }
                _ if verb.contains('.') && head.key.is_some() => {
                    // `Class.name.property=value`
                    let key = head.key.clone().unwrap_or_default();
                    let Some((target, prop)) = key.rsplit_once('.') else { unreachable!() };
                    let (class, name) = split_target(target, &at)?;
                    let Some(&k) = state.index.get(&(class, name)) else {
                        return Err(parse_err(&at, format!("`{target}`: no such object")));
                    };
                    let order = property_order(&self.objects[k].class);
                    self.objects[k].props.push(Prop {
                        key: canonical(order, prop),
                        value: head.text.clone(),
                        at: at.clone(),
                    });
                    push_props(&mut self.objects[k], rest, &at);
                }
                _ => {
                    let note = format!("{at}: `{}` read; it does not change the network", head.text);
                    if state.noted.insert(verb) {
                        self.notes.push(note);
                    }
                }
            }
        }
        Ok(())
    }
}

#[derive(Debug, Default)]
struct State {
    last: Option<usize>,
    /// (class, name) → position in `objects`: a feeder has tens of thousands.
    index: BTreeMap<(String, String), usize>,
    depth: usize,
    noted: BTreeSet<String>,
}

fn parse_err(at: &Span, reason: String) -> Error {
    Error::Parse { file: at.file.clone(), line: at.line, reason }
}

/// `class.name`, lower case; `circuit.x` stands for the circuit's source.
/// An OpenDSS `BatchEdit` name pattern: a regular expression searched
/// anywhere in the name, in the subset that feeder files use.
#[derive(Debug)]
struct Pattern {
    /// (item, repetition: `1`, `?`, `*` or `+`); `None` is `.`.
    items: Vec<(Option<char>, char)>,
    start: bool,
    end: bool,
}

impl Pattern {
    fn new(text: &str, at: &Span) -> Result<Self> {
        let mut chars: Vec<char> = text.chars().collect();
        let start = chars.first() == Some(&'^');
        if start {
            chars.remove(0);
        }
        let end = chars.last() == Some(&'$');
        if end {
            chars.pop();
        }
        let mut items: Vec<(Option<char>, char)> = Vec::new();
        for c in chars {
            match c {
                '*' | '+' | '?' => match items.last_mut() {
                    Some(last) if last.1 == '1' => last.1 = c,
                    _ => return Err(parse_err(at, format!("BatchEdit pattern `{text}`: `{c}` repeats nothing"))),
                },
                '.' => items.push((None, '1')),
                '[' | ']' | '(' | ')' | '|' | '\\' | '{' | '}' | '^' | '$' => {
                    return Err(parse_err(
                        at,
                        format!("BatchEdit pattern `{text}`: `{c}` is not supported (literals, . * + ? ^ $ are)"),
                    ));
                }
                c => items.push((Some(c), '1')),
            }
        }
        Ok(Self { items, start, end })
    }

    fn is_match(&self, name: &str) -> bool {
        let name: Vec<char> = name.chars().collect();
        let starts = if self.start { 0..=0 } else { 0..=name.len() };
        starts.into_iter().any(|s| self.match_at(0, &name[s..]))
    }

    fn match_at(&self, item: usize, rest: &[char]) -> bool {
        let Some(&(want, rep)) = self.items.get(item) else { return !self.end || rest.is_empty() };
        let fits = |c: &char| want.is_none_or(|w| w.eq_ignore_ascii_case(c));
        let (min, max) = match rep {
            '1' => (1, 1),
            '?' => (0, 1),
            '*' => (0, usize::MAX),
            _ => (1, usize::MAX),
        };
        let run = rest.iter().take_while(|c| fits(c)).count().min(max);
        (min..=run).rev().any(|k| self.match_at(item + 1, &rest[k..]))
    }
}

fn split_target(target: &str, at: &Span) -> Result<(String, String)> {
    let t = target.to_ascii_lowercase();
    match t.split_once('.') {
        Some((c, n)) if !c.is_empty() && !n.is_empty() => Ok((c.to_string(), n.to_string())),
        _ => Err(parse_err(at, format!("`{target}`: expected class.name"))),
    }
}

/// Brackets and quotes seen so far while scanning a line.
#[derive(Debug, Default)]
struct Nesting {
    depth: i32,
    quote: Option<char>,
}

impl Nesting {
    /// Takes one character; true when it stands at the top level (outside
    /// quotes and brackets) and is not itself a quote or bracket.
    fn top_level(&mut self, c: char) -> bool {
        match self.quote {
            Some(q) => {
                if c == q {
                    self.quote = None;
                }
                false
            }
            None => match c {
                '"' | '\'' => {
                    self.quote = Some(c);
                    false
                }
                '[' | '(' | '{' => {
                    self.depth += 1;
                    false
                }
                ']' | ')' | '}' => {
                    self.depth -= 1;
                    false
                }
                _ => self.depth <= 0,
            },
        }
    }

    fn open(&self) -> bool {
        self.quote.is_some() || self.depth > 0
    }
}

fn strip_comment(line: &str) -> &str {
    let mut nesting = Nesting::default();
    let mut chars = line.char_indices().peekable();
    while let Some((i, c)) = chars.next() {
        if nesting.top_level(c) && (c == '!' || (c == '/' && chars.peek().is_some_and(|&(_, n)| n == '/'))) {
            return &line[..i];
        }
    }
    line
}

#[derive(Clone, Debug)]
struct Token {
    key: Option<String>,
    text: String,
}

/// Splits a line into `key=value` and bare tokens; brackets and quotes
/// group, and their outer delimiters are removed.
fn tokenize(line: &str, at: &Span) -> Result<Vec<Token>> {
    let chars: Vec<char> = line.chars().collect();
    let mut out = Vec::new();
    let mut i = 0;
    while i < chars.len() {
        while i < chars.len() && (chars[i].is_whitespace() || chars[i] == ',') {
            i += 1;
        }
        if i >= chars.len() {
            break;
        }
        let mut key = None;
        let (first, next) = word(&chars, i, at)?;
        i = next;
        let mut text = first;
        // `key = value` with blanks around '=' is allowed.
        let mut j = i;
        while j < chars.len() && chars[j].is_whitespace() {
            j += 1;
        }
        if let Some(eq) = text.find('=').filter(|_| !text.starts_with(['[', '(', '{', '"', '\''])) {
            let (k, v) = text.split_at(eq);
            key = Some(k.trim().to_ascii_lowercase());
            let v = v[1..].to_string();
            if v.is_empty() {
                let mut k2 = i;
                while k2 < chars.len() && chars[k2].is_whitespace() {
                    k2 += 1;
                }
                if k2 < chars.len() {
                    let (w, n) = word(&chars, k2, at)?;
                    text = w;
                    i = n;
                } else {
                    text = String::new();
                }
            } else {
                text = v;
            }
        } else if j < chars.len() && chars[j] == '=' {
            key = Some(text.to_ascii_lowercase());
            let mut k2 = j + 1;
            while k2 < chars.len() && chars[k2].is_whitespace() {
                k2 += 1;
            }
            let (w, n) = if k2 < chars.len() { word(&chars, k2, at)? } else { (String::new(), k2) };
            text = w;
            i = n;
        }
        out.push(Token { key, text: unwrap_group(&text) });
    }
    Ok(out)
}

/// One word from `start`: up to a blank or comma outside brackets/quotes.
fn word(chars: &[char], start: usize, at: &Span) -> Result<(String, usize)> {
    let mut nesting = Nesting::default();
    let mut s = String::new();
    let mut i = start;
    while i < chars.len() {
        let c = chars[i];
        if nesting.top_level(c) && (c.is_whitespace() || c == ',') {
            break;
        }
        s.push(c);
        i += 1;
    }
    if nesting.open() {
        return Err(parse_err(at, format!("unclosed bracket or quote in `{s}`")));
    }
    Ok((s, i))
}

fn unwrap_group(text: &str) -> String {
    let t = text.trim();
    for (open, close) in [('[', ']'), ('(', ')'), ('{', '}'), ('"', '"'), ('\'', '\'')] {
        if t.len() >= 2 && t.starts_with(open) && t.ends_with(close) {
            let inner = &t[1..t.len() - 1];
            if matches!(open, '(' | '[' | '{')
                && let Some(v) = rpn(inner)
            {
                return v.to_string();
            }
            return inner.trim().to_string();
        }
    }
    t.to_string()
}

/// OpenDSS's inline reverse Polish arithmetic, e.g. `(0.00625 7 * 1 +)` or
/// `(115 12.47 / sqr)`: `+ - * / ^`, `sqr sqrt inv exp ln log10`, `pi`,
/// `swap`, and `sin cos tan asin acos atan atan2` in degrees, as OpenDSS's
/// calculator has them. `None` when the text is not such an expression (a
/// plain list stays a list).
fn rpn(text: &str) -> Option<f64> {
    const BINARY: [&str; 6] = ["+", "-", "*", "/", "^", "atan2"];
    const UNARY: [&str; 12] = ["sqr", "sqrt", "inv", "exp", "ln", "log10", "sin", "cos", "tan", "asin", "acos", "atan"];
    let words: Vec<String> = text
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|w| !w.is_empty())
        .map(str::to_ascii_lowercase)
        .collect();
    let is_op = |w: &str| BINARY.contains(&w) || UNARY.contains(&w) || w == "pi" || w == "swap";
    if !words.iter().any(|w| is_op(w) && w != "pi") {
        return None;
    }
    let mut stack: Vec<f64> = Vec::new();
    for w in &words {
        let w = w.as_str();
        let v = if BINARY.contains(&w) || w == "swap" {
            let (b, a) = (stack.pop()?, stack.pop()?);
            match w {
                "+" => a + b,
                "-" => a - b,
                "*" => a * b,
                "/" => a / b,
                "^" => a.powf(b),
                "atan2" => a.atan2(b).to_degrees(),
                _ => {
                    stack.push(b);
                    a
                }
            }
        } else if UNARY.contains(&w) {
            let a = stack.pop()?;
            match w {
                "sqr" => a * a,
                "sqrt" => a.sqrt(),
                "inv" => 1.0 / a,
                "exp" => a.exp(),
                "ln" => a.ln(),
                "log10" => a.log10(),
                "sin" => a.to_radians().sin(),
                "cos" => a.to_radians().cos(),
                "tan" => a.to_radians().tan(),
                "asin" => a.asin().to_degrees(),
                "acos" => a.acos().to_degrees(),
                _ => a.atan().to_degrees(),
            }
        } else if w == "pi" {
            std::f64::consts::PI
        } else {
            w.parse().ok()?
        };
        stack.push(v);
    }
    (stack.len() == 1 && stack[0].is_finite()).then(|| stack[0])
}

/// Appends a line's tokens to an object. Keys are completed from
/// abbreviations, and a bare token is positional: it sets the property after
/// the last one named on this line (the first, at the start), in OpenDSS's
/// order for the class. Classes without a known order keep bare tokens under
/// `#<position>`.
fn push_props(obj: &mut Object, tokens: &[Token], at: &Span) {
    let order = property_order(&obj.class);
    let mut next = 0;
    for (k, t) in tokens.iter().enumerate() {
        let key = match &t.key {
            Some(key) => canonical(order, key),
            None => order.get(next).map_or_else(|| format!("#{k}"), |s| (*s).to_string()),
        };
        next = order.iter().position(|p| *p == key).map_or(next + 1, |i| i + 1);
        obj.props.push(Prop { key, value: t.text.clone(), at: at.clone() });
    }
}

/// A property's full name: itself when exact, else the first property in
/// the class's order that it abbreviates (as OpenDSS allows), else itself.
fn canonical(order: &[&str], key: &str) -> String {
    if order.contains(&key) {
        return key.to_string();
    }
    order.iter().find(|p| p.starts_with(key)).map_or_else(|| key.to_string(), |p| (*p).to_string())
}

/// The leading properties of each class in OpenDSS's own order (as
/// `AllPropertyNames` lists them), which positional values and abbreviations
/// follow.
fn property_order(class: &str) -> &'static [&'static str] {
    match class {
        "line" => &[
            "bus1",
            "bus2",
            "linecode",
            "length",
            "phases",
            "r1",
            "x1",
            "r0",
            "x0",
            "c1",
            "c0",
            "rmatrix",
            "xmatrix",
            "cmatrix",
            "switch",
            "rg",
            "xg",
            "rho",
            "geometry",
            "units",
            "spacing",
            "wires",
            "earthmodel",
            "cncables",
            "tscables",
            "b1",
            "b0",
            "seasons",
            "ratings",
            "linetype",
            "normamps",
            "emergamps",
            "faultrate",
            "pctperm",
            "repair",
            "basefreq",
            "enabled",
            "like",
        ],
        "linecode" => &[
            "nphases",
            "r1",
            "x1",
            "r0",
            "x0",
            "c1",
            "c0",
            "units",
            "rmatrix",
            "xmatrix",
            "cmatrix",
            "basefreq",
            "normamps",
            "emergamps",
            "faultrate",
            "pctperm",
            "repair",
            "kron",
            "rg",
            "xg",
            "rho",
            "neutral",
            "b1",
            "b0",
            "seasons",
            "ratings",
            "linetype",
            "like",
        ],
        "transformer" => &[
            "phases",
            "windings",
            "wdg",
            "bus",
            "conn",
            "kv",
            "kva",
            "tap",
            "%r",
            "rneut",
            "xneut",
            "buses",
            "conns",
            "kvs",
            "kvas",
            "taps",
            "xhl",
            "xht",
            "xlt",
            "xscarray",
            "thermal",
            "n",
            "m",
            "flrise",
            "hsrise",
            "%loadloss",
            "%noloadloss",
            "normhkva",
            "emerghkva",
            "sub",
            "maxtap",
            "mintap",
            "numtaps",
            "subname",
            "%imag",
            "ppm_antifloat",
            "%rs",
            "bank",
            "xfmrcode",
            "xrconst",
            "x12",
            "x13",
            "x23",
            "leadlag",
            "enabled",
            "like",
        ],
        "xfmrcode" => &[
            "phases",
            "windings",
            "wdg",
            "conn",
            "kv",
            "kva",
            "tap",
            "%r",
            "rneut",
            "xneut",
            "conns",
            "kvs",
            "kvas",
            "taps",
            "xhl",
            "xht",
            "xlt",
            "xscarray",
            "thermal",
            "n",
            "m",
            "flrise",
            "hsrise",
            "%loadloss",
            "%noloadloss",
            "normhkva",
            "emerghkva",
            "maxtap",
            "mintap",
            "numtaps",
            "%imag",
            "ppm_antifloat",
            "%rs",
            "x12",
            "x13",
            "x23",
            "like",
        ],
        "load" => &[
            "phases",
            "bus1",
            "kv",
            "kw",
            "pf",
            "model",
            "yearly",
            "daily",
            "duty",
            "growth",
            "conn",
            "kvar",
            "rneut",
            "xneut",
            "status",
            "class",
            "vminpu",
            "vmaxpu",
            "vminnorm",
            "vminemerg",
            "xfkva",
            "allocationfactor",
            "kva",
            "%mean",
            "%stddev",
            "cvrwatts",
            "cvrvars",
            "kwh",
            "kwhdays",
            "cfactor",
            "cvrcurve",
            "numcust",
            "zipv",
            "%seriesrl",
            "relweight",
            "vlowpu",
            "enabled",
            "like",
        ],
        "capacitor" => &[
            "bus1",
            "bus2",
            "phases",
            "kvar",
            "kv",
            "conn",
            "cmatrix",
            "cuf",
            "r",
            "xl",
            "harm",
            "numsteps",
            "states",
            "normamps",
            "emergamps",
            "faultrate",
            "pctperm",
            "repair",
            "basefreq",
            "enabled",
            "like",
        ],
        "reactor" => &[
            "bus1",
            "bus2",
            "phases",
            "kvar",
            "kv",
            "conn",
            "rmatrix",
            "xmatrix",
            "parallel",
            "r",
            "x",
            "rp",
            "z1",
            "z2",
            "z0",
            "z",
            "rcurve",
            "lcurve",
            "lmh",
            "normamps",
            "emergamps",
            "faultrate",
            "pctperm",
            "repair",
            "basefreq",
            "enabled",
            "like",
        ],
        "vsource" | "circuit" => &[
            "bus1",
            "basekv",
            "pu",
            "angle",
            "frequency",
            "phases",
            "mvasc3",
            "mvasc1",
            "x1r1",
            "x0r0",
            "isc3",
            "isc1",
            "r1",
            "x1",
            "r0",
            "x0",
            "scantype",
            "sequence",
            "bus2",
            "z1",
            "z0",
            "z2",
            "puz1",
            "puz0",
            "puz2",
            "basemva",
            "yearly",
            "daily",
            "duty",
            "model",
            "puzideal",
            "spectrum",
            "basefreq",
            "enabled",
            "like",
        ],
        "regcontrol" => &[
            "transformer",
            "winding",
            "vreg",
            "band",
            "ptratio",
            "ctprim",
            "r",
            "x",
            "bus",
            "delay",
            "reversible",
            "revvreg",
            "revband",
            "revr",
            "revx",
            "tapdelay",
            "debugtrace",
            "maxtapchange",
            "inversetime",
            "tapwinding",
            "vlimit",
            "ptphase",
            "revthreshold",
            "revdelay",
            "revneutral",
            "eventlog",
            "remoteptratio",
            "tapnum",
            "reset",
            "ldc_z",
            "rev_z",
            "cogen",
            "basefreq",
            "enabled",
            "like",
        ],
        "capcontrol" => &[
            "element",
            "terminal",
            "capacitor",
            "type",
            "ptratio",
            "ctratio",
            "onsetting",
            "offsetting",
            "delay",
            "voltoverride",
            "vmax",
            "vmin",
            "delayoff",
            "deadtime",
            "ctphase",
            "ptphase",
            "vbus",
            "eventlog",
            "usermodel",
            "userdata",
            "pctminkvar",
            "reset",
            "controlsignal",
            "basefreq",
            "enabled",
            "like",
        ],
        "loadshape" => &[
            "npts",
            "interval",
            "mult",
            "hour",
            "mean",
            "stddev",
            "csvfile",
            "sngfile",
            "dblfile",
            "action",
            "qmult",
            "useactual",
            "pmax",
            "qmax",
            "sinterval",
            "minterval",
            "pbase",
            "qbase",
            "pmult",
            "pqcsvfile",
            "memorymapping",
            "interpolation",
            "like",
        ],
        "generator" => &[
            "phases",
            "bus1",
            "kv",
            "kw",
            "pf",
            "kvar",
            "model",
            "vminpu",
            "vmaxpu",
            "yearly",
            "daily",
            "duty",
            "dispmode",
            "dispvalue",
            "conn",
            "status",
            "class",
            "vpu",
            "maxkvar",
            "minkvar",
            "pvfactor",
            "forceon",
            "kva",
            "mva",
            "enabled",
            "like",
        ],
        "pvsystem" => &[
            "phases",
            "bus1",
            "kv",
            "irradiance",
            "pmpp",
            "%pmpp",
            "temperature",
            "pf",
            "conn",
            "kvar",
            "kva",
            "%cutin",
            "%cutout",
            "effcurve",
            "p-tcurve",
            "%r",
            "%x",
            "model",
            "vminpu",
            "vmaxpu",
            "balanced",
            "limitcurrent",
            "yearly",
            "daily",
            "duty",
            "enabled",
            "like",
        ],
        "wiredata" => &[
            "rdc",
            "rac",
            "runits",
            "gmrac",
            "gmrunits",
            "radius",
            "radunits",
            "normamps",
            "emergamps",
            "diam",
            "seasons",
            "ratings",
            "capradius",
            "like",
        ],
        "linegeometry" => &[
            "nconds",
            "nphases",
            "cond",
            "wire",
            "x",
            "h",
            "units",
            "normamps",
            "emergamps",
            "reduce",
            "spacing",
            "wires",
            "cncable",
            "tscable",
            "cncables",
            "tscables",
            "seasons",
            "ratings",
            "linetype",
            "like",
        ],
        "linespacing" => &["nconds", "nphases", "x", "h", "units", "like"],
        _ => &[],
    }
}

/// Numbers in a value: `4.16`, `[4.16, 0.48]`, `0.1 | 0.2 0.3` (the bars of
/// a triangular matrix are separators).
pub fn numbers(p: &Prop) -> Result<Vec<f64>> {
    p.value
        .split(|c: char| c.is_whitespace() || c == ',' || c == '|')
        .filter(|w| !w.is_empty())
        .map(|w| {
            w.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| parse_err(&p.at, format!("`{}={}`: `{w}` is not a finite number", p.key, p.value)))
        })
        .collect()
}

/// One number.
pub fn number(p: &Prop) -> Result<f64> {
    match numbers(p)?.as_slice() {
        [v] => Ok(*v),
        _ => Err(parse_err(&p.at, format!("`{}={}`: expected one number", p.key, p.value))),
    }
}

/// Words of a list value: `[wye wye]`, `[150 150r]`.
pub fn words(p: &Prop) -> Vec<String> {
    p.value.split(|c: char| c.is_whitespace() || c == ',').filter(|w| !w.is_empty()).map(str::to_string).collect()
}

/// A symmetric matrix from OpenDSS's lower-triangular (`a | b c | d e f`)
/// or full form, row-major, order n.
pub fn matrix(p: &Prop) -> Result<(usize, Vec<f64>)> {
    let rows: Vec<Vec<f64>> = p
        .value
        .split('|')
        .map(|r| {
            let fake = Prop { key: p.key.clone(), value: r.to_string(), at: p.at.clone() };
            numbers(&fake)
        })
        .collect::<Result<_>>()?;
    let n = rows.len();
    let lower = rows.iter().enumerate().all(|(i, r)| r.len() == i + 1);
    let full = rows.iter().all(|r| r.len() == n);
    let single = n == 1 && !rows[0].is_empty();
    let mut m = vec![0.0; n * n];
    if lower && !(full && n > 1) {
        for (i, r) in rows.iter().enumerate() {
            for (j, &v) in r.iter().enumerate() {
                m[i * n + j] = v;
                m[j * n + i] = v;
            }
        }
    } else if full {
        for (i, r) in rows.iter().enumerate() {
            m[i * n..(i + 1) * n].copy_from_slice(r);
        }
    } else if single {
        // One row holding a whole matrix, `a b c d` without bars.
        let k = rows[0].len();
        let n = (k as f64).sqrt() as usize;
        if n * n != k {
            return Err(parse_err(&p.at, format!("`{}`: {k} numbers do not make a square matrix", p.key)));
        }
        return Ok((n, rows[0].clone()));
    } else {
        return Err(parse_err(
            &p.at,
            format!(
                "`{}`: rows of lengths {:?} are neither lower-triangular nor square",
                p.key,
                rows.iter().map(Vec::len).collect::<Vec<_>>()
            ),
        ));
    }
    Ok((n, m))
}

/// Resolves `like=` by copying the named object's properties first.
pub fn resolve_like(script: &Script) -> Result<Vec<Object>> {
    let by_name: BTreeMap<(String, String), &Object> =
        script.objects.iter().map(|o| ((o.class.clone(), o.name.clone()), o)).collect();
    script
        .objects
        .iter()
        .map(|o| {
            let mut props = Vec::new();
            let mut seen = 0;
            let mut cur = o;
            let mut chain = vec![o];
            while let Some(l) = cur.props.iter().find(|p| p.key == "like") {
                let target = l.value.to_ascii_lowercase();
                let Some(base) = by_name.get(&(o.class.clone(), target.clone())) else {
                    return Err(parse_err(&l.at, format!("like={}: no {} of that name", l.value, o.class)));
                };
                seen += 1;
                if seen > 16 {
                    return Err(parse_err(&l.at, "like= chain too long (a cycle?)".into()));
                }
                chain.push(base);
                cur = base;
            }
            for obj in chain.iter().rev() {
                props.extend(obj.props.iter().filter(|p| p.key != "like").cloned());
            }
            Ok(Object { props, ..o.clone() })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Script> {
        Script::parse(text, "t.dss", Path::new("."))
    }

    #[test]
    fn objects_continuations_edits_and_groups() {
        let s = parse(
            "Clear\nNew object=circuit.x\n~ basekv=4.16 Bus1=150\nnew transformer.t phases=3 buses=[a b] kvs=[4.16 0.48] ! c\n\
             new linecode.1 nphases=3 rmatrix = (1 | 2 3 | 4 5 6)\nTransformer.t.wdg=2 Tap=(0.00625  7  * 1 +)\nSet VoltageBases=[4.16, 0.48]\nSolve\n",
        )
        .unwrap();
        let c = s.find("circuit", "x").unwrap();
        assert_eq!(c.get("basekv").unwrap().value, "4.16");
        assert_eq!(c.get("bus1").unwrap().at.line, 3);
        let t = s.find("transformer", "t").unwrap();
        assert_eq!(words(t.get("buses").unwrap()), vec!["a", "b"]);
        assert!((number(t.get("tap").unwrap()).unwrap() - 1.04375).abs() < 1e-12);
        let (n, m) = matrix(s.find("linecode", "1").unwrap().get("rmatrix").unwrap()).unwrap();
        assert_eq!((n, m[1], m[3], m[8]), (3, 2.0, 2.0, 6.0));
        assert_eq!(numbers(s.option("voltagebases").unwrap()).unwrap(), vec![4.16, 0.48]);
        assert_eq!(s.notes.len(), 1, "{:?}", s.notes);
    }

    #[test]
    fn errors_name_file_and_line() {
        let e = parse("New Line.a\n~ r1=1\nRedirect nowhere.dss\n").unwrap_err().to_string();
        assert!(e.starts_with("t.dss:3:") && e.contains("nowhere.dss"), "{e}");
        let e = parse("\n~ r1=1\n").unwrap_err().to_string();
        assert!(e.starts_with("t.dss:2:"), "{e}");
        let e = parse("New Line.a bus1=[x\n").unwrap_err().to_string();
        assert!(e.starts_with("t.dss:1:") && e.contains("unclosed"), "{e}");
        let s = parse("New Line.a r1=1x\n").unwrap();
        let e = number(s.objects[0].get("r1").unwrap()).unwrap_err().to_string();
        assert!(e.starts_with("t.dss:1:") && e.contains("1x"), "{e}");
        let e = parse("Edit Line.b r1=1\n").unwrap_err().to_string();
        assert!(e.contains("no such object"), "{e}");
        let e = parse("New Line.a\nOpen Line.b 1\n").unwrap_err().to_string();
        assert!(e.starts_with("t.dss:2:") && e.contains("Line.b`: no such object"), "{e}");
    }

    /// `BatchEdit` edits the objects of its class defined so far whose
    /// names the pattern matches anywhere; later ones and other classes are
    /// untouched. Commands that would change the network unread are errors.
    #[test]
    fn batchedit_edits_matching_objects_and_network_commands_are_refused() {
        let s = parse(
            "New Load.a1 kw=1\nNew Load.b12 kw=1\nNew Line.a1\nBatchEdit Load..* vminpu=0.85\n\
             BatchEdit Load.^b1.$ kw=7\nBatchEdit load.2 kv=0.2\nNew Load.c kw=1\n",
        )
        .unwrap();
        let vmin = |n: &str| s.find("load", n).and_then(|o| o.get("vminpu")).map(|p| p.value.clone());
        assert_eq!((vmin("a1"), vmin("b12"), vmin("c")), (Some("0.85".into()), Some("0.85".into()), None));
        assert!(s.find("line", "a1").unwrap().get("vminpu").is_none());
        let kw = |n: &str| s.find("load", n).unwrap().get("kw").unwrap().value.clone();
        assert_eq!((kw("a1"), kw("b12")), ("1".to_string(), "7".to_string()));
        assert_eq!(s.find("load", "b12").unwrap().get("kv").unwrap().at.line, 6);
        assert!(s.find("load", "a1").unwrap().get("kv").is_none());
        let e = parse("New Load.a\nBatchEdit Load.[ab] kw=1\n").unwrap_err().to_string();
        assert!(e.starts_with("t.dss:2:") && e.contains("`[` is not supported"), "{e}");
        let e = parse("New Load.a\nAllocateLoads\n").unwrap_err().to_string();
        assert!(e.starts_with("t.dss:2:") && e.contains("AllocateLoads"), "{e}");
    }

    /// The 8500-node feeder's switches read `R1=1 1 1 1`: r1, then x1, r0
    /// and x0 by position; `~` starts again at the first property.
    #[test]
    fn positional_values_and_abbreviations_follow_the_class_order() {
        let s = parse(
            "New Line.sw bus1=a bus2=b switch=y R1=1 2 3 4 Length=0.001\n~ c 5\nNew Load.l Bus1=x Conn=delta vmin=.9\n",
        )
        .unwrap();
        let line = &s.objects[0];
        let keys: Vec<(&str, &str)> = line.props.iter().map(|p| (p.key.as_str(), p.value.as_str())).collect();
        assert_eq!(
            keys,
            [
                ("bus1", "a"),
                ("bus2", "b"),
                ("switch", "y"),
                ("r1", "1"),
                ("x1", "2"),
                ("r0", "3"),
                ("x0", "4"),
                ("length", "0.001"),
                ("bus1", "c"),
                ("bus2", "5")
            ]
        );
        let load = &s.objects[1];
        assert_eq!(load.get("conn").unwrap().value, "delta");
        assert_eq!(load.get("vminpu").unwrap().value, ".9");
    }

    /// OpenDSS's calculator, as the 8500-node feeder's source reactor uses it.
    #[test]
    fn reverse_polish_values_in_any_bracket() {
        let s =
            parse("New Reactor.r x=(1.051 0.88 0.001 3 * - - 115 12.47 / sqr *) normamps={580 1.25 *} r=[2 sqrt]\n")
                .unwrap();
        let r = &s.objects[0];
        let expect = (1.051 - (0.88 - 0.003)) * (115.0f64 / 12.47).powi(2);
        assert!((number(r.get("x").unwrap()).unwrap() - expect).abs() < 1e-12);
        assert_eq!(number(r.get("normamps").unwrap()).unwrap(), 725.0);
        assert!((number(r.get("r").unwrap()).unwrap() - 2f64.sqrt()).abs() < 1e-15);
        assert_eq!(rpn("30 sin 1 2 swap /"), None, "two values left on the stack");
        assert!((rpn("30 sin").unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(rpn("1 2 swap /"), Some(2.0));
        assert_eq!(rpn("1 2 3"), None);
    }

    #[test]
    fn like_copies_properties_first() {
        let s = parse("new regcontrol.a vreg=120 band=2\nnew regcontrol.b like=a band=3\n").unwrap();
        let objs = resolve_like(&s).unwrap();
        let b = objs.iter().find(|o| o.name == "b").unwrap();
        assert_eq!(b.get("vreg").unwrap().value, "120");
        assert_eq!(b.get("band").unwrap().value, "3");
    }
}
