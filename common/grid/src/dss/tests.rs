use std::path::Path;

use super::read::rpn;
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
    let s = parse("New Reactor.r x=(1.051 0.88 0.001 3 * - - 115 12.47 / sqr *) normamps={580 1.25 *} r=[2 sqrt]\n")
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

/// The compact table reads back as one ordered list per class, without repeats.
#[test]
fn every_class_in_the_property_table_lists_distinct_properties() {
    let classes = ["line", "linecode", "transformer", "xfmrcode", "load", "capacitor", "reactor", "circuit"];
    for class in classes.iter().chain(&["regcontrol", "capcontrol", "loadshape", "generator", "pvsystem"]) {
        let order = super::props::order(class);
        assert!(order.len() > 5, "{class}: {order:?}");
        let distinct: std::collections::BTreeSet<_> = order.iter().collect();
        assert_eq!(distinct.len(), order.len(), "{class} repeats a property");
        assert!(order.iter().all(|p| !p.ends_with(':')), "{class}");
    }
    assert_eq!(&super::props::order("line")[..5], ["bus1", "bus2", "linecode", "length", "phases"]);
    assert_eq!(super::props::order("wiredata").first(), Some(&"rdc"));
    assert!(super::props::order("unknownclass").is_empty());
}
