use super::*;
use crate::dss::Script;
use crate::feeder::Feeder;
use std::path::Path;

const SCRIPT: &str = "New Circuit.geo basekv=4.16 bus1=src\n\
    New WireData.ACSR_336 GMRac=0.0255 Rac=0.306 Runits=mi GMRunits=ft diam=0.721 radunits=in\n\
    New WireData.ACSR_4/0 GMRac=0.00814 Rdc=0.5 Rac=0.592 Runits=mi GMRunits=ft diam=0.563 radunits=in\n\
    New WireData.ACSR_1/0 gmr=0.00446 rdc=1.12 runits=mi gmrunits=ft radius=0.199 radunits=in\n\
    New WireData.gonly gmrac=0.01 gmrunits=ft rac=0.5 runits=mi\n\
    New WireData.capr rdc=0.4 runits=km radius=0.5 capradius=0.6 radunits=cm\n\
    New LineGeometry.g500 nconds=4 nphases=3 reduce=yes\n\
    ~ cond=1 wire=ACSR_336 x=-4 h=28 units=ft\n~ cond=2 wire=ACSR_336 x=-1.5 h=28\n\
    ~ cond=3 wire=ACSR_336 x=3 h=28\n~ cond=4 wire=ACSR_4/0 x=0 h=24\n\
    New LineGeometry.g4 like=g500 reduce=no\n\
    New LineSpacing.s1 nconds=2 nphases=1 units=m x=[0 0.3] h=[9 8]\n\
    New LineSpacing.s2 nconds=3 nphases=3 x=[-4 -1.5 3] h=[28 28 28]\n\
    New Line.a bus1=src bus2=b geometry=g500 length=0.5 units=mi\n\
    New Line.b bus1=src.1.2.3.4 bus2=c.1.2.3.4 geometry=g4 length=300 units=ft\n\
    New Line.c bus1=src.1 bus2=d.1 spacing=s1 wires=[ACSR_1/0 ACSR_1/0] length=1 units=km\n\
    New Line.e bus1=src bus2=f geometry=g500 length=100 units=m earthmodel=carson\n\
    New Line.f bus1=src bus2=g geometry=g500 length=100 earthmodel=fullcarson\n\
    New Line.g bus1=src bus2=h geometry=g500 length=2 units=kft rho=30\n\
    New Line.s bus1=src bus2=s2 spacing=s2 wires=[ACSR_336 ACSR_336 ACSR_336] length=1 units=kft\n\
    New Line.w bus1=src bus2=w spacing=s2 wires=[gonly capr gonly] length=1 units=kft\n";

/// OpenDSS's own `Yprim` (dss-python 0.15.7) for lines covering each
/// earth model, Kron reduction and none, `rho`, a line's own spacing and
/// wires, and WireData's defaults (GMR only; R_dc only; a capacitance
/// radius). Per line: the series entries Y[a, a'] and Y[a, b'] (a' at
/// the far end) and the shunt entries Y_sh[a, a] and Y_sh[a, b], where
/// Y_sh = Y[near, near] + Y[near, far] is the capacitance's half.
/// OpenDSS computes each geometry's matrices once and reuses them; these
/// values come from one geometry per line, so that each line's own earth
/// model and rho count.
#[test]
fn line_admittance_matches_opendss_yprim() {
    type Entry = Option<(f64, f64)>;
    let want: [(&str, Entry, Entry, Entry, Entry); 8] = [
        (
            "line.a",
            Some((-0.9732556492520599, 2.0449821561007324)),
            Some((0.48033169476744136, -0.6982443109014779)),
            Some((0.0, 1.4200781945916674e-06)),
            Some((0.0, -4.582835886335346e-07)),
        ),
        (
            "line.b",
            Some((-8.56464971341813, 17.99584297368645)),
            Some((4.226918913953487, -6.144549935933006)),
            Some((0.0, 1.6137252245584932e-07)),
            Some((0.0, -5.2077680834372586e-08)),
        ),
        ("line.c", Some((-0.6092059296671805, 0.5959070397088453)), None, Some((0.0, 1.4540273896024303e-06)), None),
        (
            "line.e",
            Some((-7.932831529027732, 16.31370389982311)),
            Some((3.8720115831656017, -5.608451970227836)),
            Some((0.0, 1.76479137081742e-07)),
            Some((0.0, -5.695284421847191e-08)),
        ),
        (
            "line.f",
            Some((-7.92912711799741, 16.31190377312697)),
            Some((3.8752358293406752, -5.61029347591454)),
            Some((0.0, 1.76479137081742e-07)),
            Some((0.0, -5.695284421847191e-08)),
        ),
        (
            "line.g",
            Some((-1.289809038945014, 2.71406131428367)),
            Some((0.6305283741578861, -0.9082974878315897)),
            Some((0.0, 1.0758168138558233e-06)),
            Some((0.0, -3.471845367863935e-07)),
        ),
        (
            "line.s",
            Some((-2.4242935252311275, 5.186046224412635)),
            Some((1.4416469654671913, -2.074863594146991)),
            Some((0.0, 5.254470396565125e-07)),
            Some((0.0, -1.8947820201731247e-07)),
        ),
        (
            "line.w",
            Some((-2.3986250681583376, 3.752562854595806)),
            Some((1.3488729031706619, -1.034351768398789)),
            Some((0.0, 4.5629478373498955e-07)),
            Some((0.0, -1.5740981806899867e-07)),
        ),
    ];
    let f = Feeder::from_script(&Script::parse(SCRIPT, "geo.dss", Path::new(".")).unwrap()).unwrap();
    for (name, series_aa, series_ab, shunt_aa, shunt_ab) in want {
        let e = f.elements.iter().find(|e| e.name == name).unwrap();
        let n = e.nodes.len();
        let h = n / 2;
        let y = |i: usize, j: usize| e.y[i * n + j];
        let got = [
            Some(y(0, h)),
            (h > 1).then(|| y(0, h + 1)),
            Some(y(0, 0) + y(0, h)),
            (h > 1).then(|| y(0, 1) + y(0, h + 1)),
        ];
        for (g, w) in got.into_iter().zip([series_aa, series_ab, shunt_aa, shunt_ab]) {
            let (Some(g), Some((re, im))) = (g, w) else { continue };
            let w = c64::new(re, im);
            assert!((g - w).norm() < 1e-9 * w.norm(), "{name}: {g} vs OpenDSS {w}");
        }
    }
}

#[test]
fn bessel_series_match_closed_forms() {
    // I0(x) and I1(x) at x = 1 (Abramowitz & Stegun, table 9.8), and
    // I1(z) = -j·J1(jz)-style symmetry: I1(-z) = -I1(z), I0(-z) = I0(z).
    assert!((bessel_i0(c64::new(1.0, 0.0)).re - 1.2660658777520082).abs() < 1e-12);
    assert!((bessel_i1(c64::new(1.0, 0.0)).re - 0.5651591039924851).abs() < 1e-12);
    let z = c64::new(0.7, 1.3);
    assert!((bessel_i0(-z) - bessel_i0(z)).norm() < 1e-14);
    assert!((bessel_i1(-z) + bessel_i1(z)).norm() < 1e-14);
}

#[test]
fn bad_geometries_name_file_and_line() {
    let wire = "New WireData.w gmrac=0.01 rac=0.3 runits=mi gmrunits=ft radius=0.02\n";
    for (body, expect) in [
        ("New LineGeometry.g nconds=2 nphases=1\n~ cond=1 wire=nope x=0 h=9\n", "wire=nope: no such WireData"),
        ("New LineGeometry.g nconds=2 nphases=1\n~ cond=3 wire=w\n", "cond=3: linegeometry.g has 2 conductors"),
        ("New LineGeometry.g nconds=2 nphases=1\n~ cond=1 wire=w x=0 h=9\n", "conductor 2 has no wire="),
        (
            "New LineGeometry.g nconds=2 nphases=1 wires=[w w]\n~ cond=1 x=0 h=9\n~ cond=2 x=0 h=0\n",
            "height must be > 0",
        ),
        (
            "New LineGeometry.g nconds=2 nphases=1 wires=[w w]\n~ cond=1 x=0 h=9\n~ cond=2 x=0 h=9\n",
            "occupy the same space",
        ),
        ("New LineGeometry.g nconds=2 reduce=yes wires=[w w]\n~ cond=1 x=0 h=9\n~ cond=2 x=1 h=9\n", "needs nphases"),
        ("New LineGeometry.g nconds=2 wires=[w]\n", "wires: 1 names for 2 conductors"),
        ("New LineGeometry.g nconds=1 cncable=c\n", "cncable (cable constants) is not supported"),
        ("New WireData.v rac=0.3\n", "give GMRac, radius or diam"),
        ("New WireData.v gmrac=0.01\n", "give Rdc or Rac"),
        ("New LineSpacing.s nconds=2 x=[0 1] h=[9]\n", "h has 1 values for 2 conductors"),
        ("New Line.l bus1=a bus2=b geometry=nope\n", "geometry=nope: no such LineGeometry"),
        ("New Line.l bus1=a bus2=b spacing=nope wires=[w w w]\n", "spacing=nope: no such LineSpacing"),
        (
            "New LineSpacing.s nconds=2 x=[0 1] h=[9 9]\nNew Line.l bus1=a bus2=b spacing=s wires=[w]\n",
            "wires: 1 names",
        ),
        ("New Line.l bus1=a bus2=b wires=[w w w]\n", "spacing= and wires= go together"),
        (
            "New LineSpacing.s nconds=3 x=[0 1 2] h=[9 9 9]\nNew Line.l bus1=a bus2=b spacing=s wires=[w w w] earthmodel=flat\n",
            "earthmodel=flat",
        ),
    ] {
        let text = format!("New Circuit.c\n{wire}{body}");
        let s = Script::parse(&text, "g.dss", Path::new(".")).unwrap();
        let e = Feeder::from_script(&s).unwrap_err().to_string();
        assert!(e.starts_with("g.dss:") && e.contains(expect), "{body}: {e}");
    }
}

#[test]
fn the_last_impedance_given_wins() {
    // A line code after a geometry replaces it, and a geometry after a line code.
    let base = "New Circuit.c\nNew WireData.w gmrac=0.01 rac=0.3 runits=mi gmrunits=ft radius=0.02\n\
                New LineGeometry.g nconds=3 nphases=3 wires=[w w w]\n~ cond=1 x=0 h=9\n~ cond=2 x=1 h=9\n~ cond=3 x=2 h=9\n\
                New LineCode.lc nphases=3 r1=0.1 x1=0.2 r0=0.3 x0=0.6 units=km\n";
    let series = |line: &str| {
        let s = Script::parse(&format!("{base}{line}"), "g.dss", Path::new(".")).unwrap();
        let f = Feeder::from_script(&s).unwrap();
        let e = f.elements.iter().find(|e| e.name == "line.l").unwrap();
        e.y[3]
    };
    let code = series("New Line.l bus1=a bus2=b linecode=lc length=1 units=km\n");
    let geo = series("New Line.l bus1=a bus2=b geometry=g length=1 units=km\n");
    assert!((code - geo).norm() > 0.1 * code.norm());
    assert_eq!(series("New Line.l bus1=a bus2=b geometry=g linecode=lc length=1 units=km\n"), code);
    assert_eq!(series("New Line.l bus1=a bus2=b linecode=lc geometry=g length=1 units=km\n"), geo);
}
