//! Reading a script: lines, tokens, redirects, commands and edits.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use super::{Object, Prop, Script, Span, err, props};
use crate::{Error, Result};

impl Script {
    pub(super) fn read_file(&mut self, path: &Path, from: Option<&Span>, state: &mut State) -> Result<()> {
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
            return Err(err(&at, "redirects nest more than 32 deep (a cycle?)".into()));
        }
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        self.read_text(&text, &path.display().to_string(), &dir, state)?;
        state.depth -= 1;
        Ok(())
    }

    pub(super) fn read_text(&mut self, text: &str, file: &str, dir: &Path, state: &mut State) -> Result<()> {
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
                        return Err(err(&at, "`~` continues nothing: no object has been defined yet".into()));
                    };
                    push_props(obj, rest, &at);
                }
                "new" | "edit" => {
                    let (target, rest) = match rest.split_first() {
                        Some((t, r)) if t.key.as_deref() == Some("object") || t.key.is_none() => (t.text.clone(), r),
                        _ => return Err(err(&at, format!("`{verb}` needs class.name"))),
                    };
                    let (class, name) = split_target(&target, &at)?;
                    let k = match (verb.as_str(), state.index.get(&(class.clone(), name.clone())).copied()) {
                        ("edit", None) => return Err(err(&at, format!("`Edit {class}.{name}`: no such object"))),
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
                        return Err(err(&at, format!("`{verb}` needs a file name")));
                    };
                    let path = dir.join(target.text.trim());
                    // `~` after a redirect continues the last object defined, wherever it was.
                    self.read_file(&path, Some(&at), state)?;
                }
                "set" => {
                    for t in rest {
                        let Some(key) = &t.key else {
                            return Err(err(&at, format!("`Set {}`: expected option=value", t.text)));
                        };
                        self.options.push(Prop { key: key.clone(), value: t.text.clone(), at: at.clone() });
                    }
                }
                "open" | "close" => {
                    // `Open Line.sw1 1`: OpenDSS opens a terminal; its buses stay, no current flows.
                    let Some(target) = rest.first() else {
                        return Err(err(&at, format!("`{verb}` needs class.name")));
                    };
                    let (class, name) = split_target(&target.text, &at)?;
                    let Some(&k) = state.index.get(&(class, name)) else {
                        return Err(err(&at, format!("`{verb} {}`: no such object", target.text)));
                    };
                    let value = if verb == "open" { "yes" } else { "no" };
                    self.objects[k].props.push(Prop { key: "open".into(), value: value.into(), at: at.clone() });
                }
                "batchedit" => {
                    let Some((target, rest)) = rest.split_first().filter(|(t, _)| t.key.is_none()) else {
                        return Err(err(&at, "`BatchEdit` needs class.pattern".into()));
                    };
                    let (class, pattern) = split_target(&target.text, &at)?;
                    let matcher = Pattern::new(&pattern, &at)?;
                    for obj in self.objects.iter_mut().filter(|o| o.class == class && matcher.is_match(&o.name)) {
                        push_props(obj, rest, &at);
                    }
                }
                "allocateloads" | "disable" | "enable" | "reduce" | "rotate" | "makebuslist" | "remove"
                | "setkvbase" | "setloadandgenkv" | "interpolate" | "relcalc" | "capacity" => {
                    return Err(err(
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
                        return Err(err(&at, format!("`{target}`: no such object")));
                    };
                    let order = props::order(&self.objects[k].class);
                    self.objects[k].props.push(Prop {
                        key: props::canonical(order, prop),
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
pub(super) struct State {
    last: Option<usize>,
    /// (class, name) → position in `objects`: a feeder has tens of thousands.
    index: BTreeMap<(String, String), usize>,
    depth: usize,
    noted: BTreeSet<String>,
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
                    _ => return Err(err(at, format!("BatchEdit pattern `{text}`: `{c}` repeats nothing"))),
                },
                '.' => items.push((None, '1')),
                '[' | ']' | '(' | ')' | '|' | '\\' | '{' | '}' | '^' | '$' => {
                    return Err(err(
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
        _ => Err(err(at, format!("`{target}`: expected class.name"))),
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
        return Err(err(at, format!("unclosed bracket or quote in `{s}`")));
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
pub(super) fn rpn(text: &str) -> Option<f64> {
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
    let order = props::order(&obj.class);
    let mut next = 0;
    for (k, t) in tokens.iter().enumerate() {
        let key = match &t.key {
            Some(key) => props::canonical(order, key),
            None => order.get(next).map_or_else(|| format!("#{k}"), |s| (*s).to_string()),
        };
        next = order.iter().position(|p| *p == key).map_or(next + 1, |i| i + 1);
        obj.props.push(Prop { key, value: t.text.clone(), at: at.clone() });
    }
}
