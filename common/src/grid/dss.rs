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
//! - values in `[…]`, `(…)`, `{…}`, `"…"` or `'…'`; `(…)` holding reverse
//!   Polish arithmetic, as OpenDSS allows, is evaluated.
//!
//! Commands that do not change the network (`Solve`, `CalcVoltageBases`,
//! `BusCoords`, `Show`, `Plot`, …) are accepted and noted once each.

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
                    let k = match (verb.as_str(), self.objects.iter().position(|o| o.class == class && o.name == name))
                    {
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
                            self.objects.push(Object { class, name, props: Vec::new(), at: at.clone() });
                            self.objects.len() - 1
                        }
                        _ => unreachable!(),
                    };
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
                "clear" | "clearall" => {
                    *self = Script::default();
                    state.last = None;
                }
                _ if verb.contains('.') && head.key.is_some() => {
                    // `Class.name.property=value`
                    let key = head.key.clone().unwrap_or_default();
                    let Some((target, prop)) = key.rsplit_once('.') else { unreachable!() };
                    let (class, name) = split_target(target, &at)?;
                    let Some(k) = self.objects.iter().position(|o| o.class == class && o.name == name) else {
                        return Err(parse_err(&at, format!("`{target}`: no such object")));
                    };
                    self.objects[k].props.push(Prop {
                        key: prop.to_string(),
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
    depth: usize,
    noted: BTreeSet<String>,
}

fn parse_err(at: &Span, reason: String) -> Error {
    Error::Parse { file: at.file.clone(), line: at.line, reason }
}

/// `class.name`, lower case; `circuit.x` stands for the circuit's source.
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
            if open == '('
                && let Some(v) = rpn(inner)
            {
                return v.to_string();
            }
            return inner.trim().to_string();
        }
    }
    t.to_string()
}

/// OpenDSS's inline reverse Polish arithmetic, e.g. `(0.00625 7 * 1 +)`.
/// `None` when the text is not such an expression (a plain list stays a list).
fn rpn(text: &str) -> Option<f64> {
    let words: Vec<&str> = text.split(|c: char| c.is_whitespace() || c == ',').filter(|w| !w.is_empty()).collect();
    if !words.iter().any(|w| matches!(*w, "+" | "-" | "*" | "/")) {
        return None;
    }
    let mut stack: Vec<f64> = Vec::new();
    for w in words {
        let v = match w {
            "+" | "-" | "*" | "/" => {
                let (b, a) = (stack.pop()?, stack.pop()?);
                match w {
                    "+" => a + b,
                    "-" => a - b,
                    "*" => a * b,
                    _ => a / b,
                }
            }
            _ => w.parse().ok()?,
        };
        stack.push(v);
    }
    (stack.len() == 1).then(|| stack[0])
}

/// Appends a line's tokens to an object. A bare token is positional
/// (OpenDSS fills properties in order); no element this project models
/// relies on that, so they are kept under the key `#<position>`.
fn push_props(obj: &mut Object, tokens: &[Token], at: &Span) {
    for (k, t) in tokens.iter().enumerate() {
        let key = t.key.clone().unwrap_or_else(|| format!("#{k}"));
        obj.props.push(Prop { key, value: t.text.clone(), at: at.clone() });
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
