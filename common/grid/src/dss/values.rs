//! Property values: numbers, lists, matrices, lengths, and `like=`.

use std::collections::BTreeMap;

use super::{Object, Prop, Script, Span, err};
use crate::Result;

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
                .ok_or_else(|| err(&p.at, format!("`{}={}`: `{w}` is not a finite number", p.key, p.value)))
        })
        .collect()
}

/// One number.
pub fn number(p: &Prop) -> Result<f64> {
    match numbers(p)?.as_slice() {
        [v] => Ok(*v),
        _ => Err(err(&p.at, format!("`{}={}`: expected one number", p.key, p.value))),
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
            return Err(err(&p.at, format!("`{}`: {k} numbers do not make a square matrix", p.key)));
        }
        return Ok((n, rows[0].clone()));
    } else {
        return Err(err(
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
                    return Err(err(&l.at, format!("like={}: no {} of that name", l.value, o.class)));
                };
                seen += 1;
                if seen > 16 {
                    return Err(err(&l.at, "like= chain too long (a cycle?)".into()));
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

pub(crate) fn num(o: &Object, key: &str, default: f64) -> Result<f64> {
    o.get(key).map_or(Ok(default), number)
}

pub(crate) fn yes(p: &Prop) -> bool {
    matches!(p.value.to_ascii_lowercase().chars().next(), Some('y' | 't'))
}

/// Metres per length unit.
pub(crate) fn unit_length(unit: &str, at: &Span) -> Result<Option<f64>> {
    Ok(Some(match unit.to_ascii_lowercase().as_str() {
        "none" | "" => return Ok(None),
        "mi" => 1609.344,
        "kft" => 304.8,
        "km" => 1000.0,
        "m" => 1.0,
        "ft" => 0.3048,
        "in" => 0.0254,
        "cm" => 0.01,
        "mm" => 0.001,
        other => return Err(err(at, format!("units={other}: expected none, mi, kft, km, m, ft, in, cm or mm"))),
    }))
}
