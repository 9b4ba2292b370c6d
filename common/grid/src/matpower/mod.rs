//! MATPOWER case format version 2: `mpc.baseMVA`, `mpc.bus`, `mpc.gen` and
//! `mpc.branch`. Comments (`%`), `;` or newlines between rows, commas or
//! blanks between columns and `...` continuations are understood; every
//! other field (`mpc.gencost`, `mpc.bus_name`, …) is skipped. Errors name the
//! file and line.

pub mod pf;
pub mod ybus;

use std::path::Path;

use crate::{Error, Result};

/// A bus's type code (MATPOWER's `BUS_TYPE`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BusKind {
    Pq,
    Pv,
    Ref,
    Isolated,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Bus {
    pub id: u32,
    pub kind: BusKind,
    /// Demand, MW and MVAr.
    pub pd: f64,
    pub qd: f64,
    /// Shunt conductance and susceptance, MW and MVAr at 1 pu.
    pub gs: f64,
    pub bs: f64,
    /// Stored voltage magnitude (pu) and angle (degrees).
    pub vm: f64,
    pub va: f64,
    pub base_kv: f64,
    pub vmax: f64,
    pub vmin: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Gen {
    pub bus: u32,
    pub pg: f64,
    pub qg: f64,
    pub qmax: f64,
    pub qmin: f64,
    /// Voltage set point, pu.
    pub vg: f64,
    pub mbase: f64,
    pub in_service: bool,
    pub pmax: f64,
    pub pmin: f64,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Branch {
    pub from: u32,
    pub to: u32,
    /// Series resistance and reactance, total line charging susceptance, pu.
    pub r: f64,
    pub x: f64,
    pub b: f64,
    pub rate_a: f64,
    /// Off-nominal tap ratio (0 means a line, ratio 1) and phase shift, degrees.
    pub ratio: f64,
    pub angle: f64,
    pub in_service: bool,
}

/// One MATPOWER case.
#[derive(Clone, Debug, PartialEq)]
pub struct Case {
    pub name: String,
    pub base_mva: f64,
    pub buses: Vec<Bus>,
    pub gens: Vec<Gen>,
    pub branches: Vec<Branch>,
}

impl Case {
    /// Reads and parses the case file at `path`.
    pub fn load(path: &Path) -> Result<Self> {
        let text =
            std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.display().to_string(), source })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses a case; `file` names it in errors.
    pub fn parse(text: &str, file: &str) -> Result<Self> {
        let err = |line: usize, reason: String| Error::Parse { file: file.to_string(), line, reason };
        let fields = statements(text, file)?;
        let find = |name: &str| fields.iter().find(|f| f.name == name);
        let name = text
            .lines()
            .find_map(|l| l.trim().strip_prefix("function"))
            .and_then(|l| l.split('=').nth(1))
            .map_or_else(|| "case".to_string(), |n| n.trim().to_string());
        if let Some(v) = find("version")
            && v.text.trim().trim_matches('\'') != "2"
        {
            return Err(err(
                v.line,
                format!("MATPOWER case format version {} (only version 2 is read)", v.text.trim()),
            ));
        }
        let base = find("baseMVA").ok_or_else(|| err(1, "no `mpc.baseMVA`".into()))?;
        let base_mva = number(base.text.trim(), base.line, file)?;
        if !(base_mva.is_finite() && base_mva > 0.0) {
            return Err(err(base.line, format!("mpc.baseMVA must be a positive number, got {base_mva}")));
        }
        let matrix = |name: &str, min_cols: usize, finite: &[usize]| -> Result<Vec<Row>> {
            let f = find(name).ok_or_else(|| err(1, format!("no `mpc.{name}` matrix")))?;
            let rows = rows(f, file)?;
            for r in &rows {
                if r.values.len() < min_cols {
                    return Err(err(
                        r.line,
                        format!("mpc.{name} row has {} columns, expected at least {min_cols}", r.values.len()),
                    ));
                }
                if let Some(&c) = finite.iter().find(|&&c| !r.values[c].is_finite()) {
                    return Err(err(
                        r.line,
                        format!("mpc.{name} column {} is {}, expected a finite number", c + 1, r.values[c]),
                    ));
                }
            }
            Ok(rows)
        };
        let id = |v: f64, line: usize, what: &str| -> Result<u32> {
            if v.fract() == 0.0 && v >= 1.0 && v <= u32::MAX as f64 {
                Ok(v as u32)
            } else {
                Err(err(line, format!("{what} must be a positive whole number, got {v}")))
            }
        };

        let mut buses = Vec::new();
        for r in matrix("bus", 13, &[0, 1, 2, 3, 4, 5, 7, 8, 9])? {
            let v = &r.values;
            let kind = match v[1] as i64 {
                1 => BusKind::Pq,
                2 => BusKind::Pv,
                3 => BusKind::Ref,
                4 => BusKind::Isolated,
                _ => return Err(err(r.line, format!("bus type {} (expected 1 PQ, 2 PV, 3 ref or 4 isolated)", v[1]))),
            };
            let bus = Bus {
                id: id(v[0], r.line, "bus_i")?,
                kind,
                pd: v[2],
                qd: v[3],
                gs: v[4],
                bs: v[5],
                vm: v[7],
                va: v[8],
                base_kv: v[9],
                vmax: v[11],
                vmin: v[12],
            };
            if buses.iter().any(|b: &Bus| b.id == bus.id) {
                return Err(err(r.line, format!("bus {} appears twice", bus.id)));
            }
            buses.push(bus);
        }
        let known = |bus: u32, line: usize, what: &str| -> Result<u32> {
            if buses.iter().any(|b| b.id == bus) {
                Ok(bus)
            } else {
                Err(err(line, format!("{what} {bus} is not in mpc.bus")))
            }
        };
        let mut gens = Vec::new();
        for r in matrix("gen", 10, &[0, 1, 2, 5, 7])? {
            let v = &r.values;
            gens.push(Gen {
                bus: known(id(v[0], r.line, "gen bus")?, r.line, "gen bus")?,
                pg: v[1],
                qg: v[2],
                qmax: v[3],
                qmin: v[4],
                vg: v[5],
                mbase: v[6],
                in_service: v[7] > 0.0,
                pmax: v[8],
                pmin: v[9],
            });
        }
        let mut branches = Vec::new();
        for r in matrix("branch", 11, &[0, 1, 2, 3, 4, 8, 9, 10])? {
            let v = &r.values;
            let branch = Branch {
                from: known(id(v[0], r.line, "fbus")?, r.line, "fbus")?,
                to: known(id(v[1], r.line, "tbus")?, r.line, "tbus")?,
                r: v[2],
                x: v[3],
                b: v[4],
                rate_a: v[5],
                ratio: v[8],
                angle: v[9],
                in_service: v[10] > 0.0,
            };
            if branch.from == branch.to {
                return Err(err(r.line, format!("branch from bus {} to itself", branch.from)));
            }
            branches.push(branch);
        }
        Ok(Self { name, base_mva, buses, gens, branches })
    }
}

/// `mpc.<name> = <text>`, with the line it starts on.
#[derive(Debug)]
struct Field {
    name: String,
    line: usize,
    /// The value's text, with comments removed; a matrix keeps its lines
    /// (with their numbers) so rows can be reported by line.
    text: String,
    lines: Vec<(usize, String)>,
}

#[derive(Debug)]
struct Row {
    line: usize,
    values: Vec<f64>,
}

/// A line without its `%` comment (a `%` inside '…' is text, not a comment).
fn strip_comment(line: &str) -> &str {
    let mut quoted = false;
    for (i, c) in line.char_indices() {
        match c {
            '\'' => quoted = !quoted,
            '%' if !quoted => return &line[..i],
            _ => {}
        }
    }
    line
}

/// The case's `mpc.*` assignments. Matrices (`[ … ]`) and cell arrays
/// (`{ … }`) run until their closing bracket; `...` joins a line to the next.
fn statements(text: &str, file: &str) -> Result<Vec<Field>> {
    let mut out: Vec<Field> = Vec::new();
    let mut open: Option<(Field, char)> = None;
    for (i, raw) in text.lines().enumerate() {
        let n = i + 1;
        let line = strip_comment(raw).trim();
        // `...` continues the statement; MATLAB ignores the rest of the line.
        let line = line.find("...").map_or(line, |i| &line[..i]);
        if let Some((field, close)) = open.as_mut() {
            if let Some(pos) = line.find(*close) {
                field.lines.push((n, line[..pos].to_string()));
                let (field, _) = open.take().expect("open");
                out.push(field);
            } else {
                field.lines.push((n, line.to_string()));
            }
            continue;
        }
        let Some(rest) = line.strip_prefix("mpc.") else { continue };
        let Some((name, value)) = rest.split_once('=') else { continue };
        let (name, value) = (name.trim().to_string(), value.trim());
        let mut field = Field { name, line: n, text: value.trim_end_matches(';').to_string(), lines: Vec::new() };
        if let Some(body) = value.strip_prefix('[').or_else(|| value.strip_prefix('{')) {
            let close = if value.starts_with('[') { ']' } else { '}' };
            if let Some(pos) = body.find(close) {
                field.lines.push((n, body[..pos].to_string()));
                out.push(field);
            } else {
                field.lines.push((n, body.to_string()));
                open = Some((field, close));
            }
        } else {
            out.push(field);
        }
    }
    if let Some((field, close)) = open {
        return Err(Error::Parse {
            file: file.to_string(),
            line: field.line,
            reason: format!("mpc.{} opened here is never closed with `{close}`", field.name),
        });
    }
    Ok(out)
}

fn number(token: &str, line: usize, file: &str) -> Result<f64> {
    let v: f64 = token.parse().map_err(|_| Error::Parse {
        file: file.to_string(),
        line,
        reason: format!("`{token}` is not a number"),
    })?;
    if v.is_nan() {
        return Err(Error::Parse { file: file.to_string(), line, reason: "NaN is not a value".into() });
    }
    Ok(v)
}

/// A matrix's rows: split at `;` and at line ends, columns at blanks and commas.
fn rows(f: &Field, file: &str) -> Result<Vec<Row>> {
    let mut out = Vec::new();
    for (line, text) in &f.lines {
        for part in text.split(';') {
            let values = part
                .split(|c: char| c.is_whitespace() || c == ',')
                .filter(|t| !t.is_empty())
                .map(|t| number(t, *line, file))
                .collect::<Result<Vec<f64>>>()?;
            if !values.is_empty() {
                out.push(Row { line: *line, values });
            }
        }
    }
    let widths: Vec<usize> = out.iter().map(|r| r.values.len()).collect();
    if let Some(r) = out.iter().find(|r| Some(&r.values.len()) != widths.first()) {
        return Err(Error::Parse {
            file: file.to_string(),
            line: r.line,
            reason: format!("mpc.{} row has {} columns where the first row has {}", f.name, r.values.len(), widths[0]),
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../data/matpower").join(name)
    }

    #[test]
    fn the_ieee_cases_parse_to_their_published_sizes() {
        // (file, buses, generators, branches) as the IEEE test systems define them.
        for (file, nb, ng, nl) in [("case14.m", 14, 5, 20), ("case_ieee30.m", 30, 6, 41), ("case300.m", 300, 69, 411)] {
            let c = Case::load(&data(file)).unwrap();
            assert_eq!((c.buses.len(), c.gens.len(), c.branches.len()), (nb, ng, nl), "{file}");
            assert_eq!(c.base_mva, 100.0);
        }
        let c = Case::load(&data("case14.m")).unwrap();
        assert_eq!(c.name, "case14");
        assert_eq!(c.buses[0].kind, BusKind::Ref);
        // Bus 9 of case14 carries a 19 MVAr shunt capacitor; branch 5-6 is a transformer at 0.932.
        assert_eq!(c.buses[8].bs, 19.0);
        let t = c.branches.iter().find(|b| (b.from, b.to) == (5, 6)).unwrap();
        assert_eq!((t.ratio, t.x), (0.932, 0.25202));
    }

    #[test]
    fn separators_comments_and_continuations_are_read_as_matlab_does() {
        let text = "function mpc = tiny\nmpc.version = '2';\nmpc.baseMVA = 100; % base\n\
            mpc.bus = [ 1 3 0 0 0 0 1 1 0 10 1 1.1 0.9; 2 1 5, 1, 0 0 1 1 0 10 1 1.1 0.9 ... cont\n];\n\
            mpc.gen = [1 0 0 9 -9 1 100 1 10 0];\nmpc.branch = [\n 1 2 0.01 0.1 0 0 0 0 0 0 1 % one line\n];\n\
            mpc.bus_name = { 'a%b'; 'c' };\n";
        let c = Case::parse(text, "tiny.m").unwrap();
        assert_eq!(c.name, "tiny");
        assert_eq!(c.buses.len(), 2);
        assert_eq!(c.buses[1].pd, 5.0);
        assert_eq!(c.branches[0].x, 0.1);
    }

    #[test]
    fn malformed_cases_fail_naming_the_file_and_line() {
        let good = std::fs::read_to_string(data("case14.m")).unwrap();
        let cases: [(&str, String, usize, &str); 5] = [
            // A truncated bus matrix: the file ends inside it.
            ("truncated", good[..good.find("\t5\t1\t7.6").unwrap()].to_string(), 24, "never closed"),
            ("bad number", good.replacen("47.8", "47.8x", 1), 28, "`47.8x` is not a number"),
            ("unknown bus", good.replacen("\t1\t5\t0.05403", "\t1\t55\t0.05403", 1), 55, "tbus 55 is not in mpc.bus"),
            (
                "short row",
                good.replacen("\t3\t4\t0.06701\t0.17103\t0.0128\t0\t0\t0\t0\t0\t1\t-360\t360;", "\t3\t4\t0.06701;", 1),
                59,
                "columns",
            ),
            ("version", good.replacen("mpc.version = '2'", "mpc.version = '1'", 1), 16, "version"),
        ];
        for (what, text, line, needle) in cases {
            let e = Case::parse(&text, "case14.m").expect_err(what);
            let msg = e.to_string();
            assert!(msg.starts_with(&format!("case14.m:{line}: ")) && msg.contains(needle), "{what}: {msg}");
        }
    }
}
