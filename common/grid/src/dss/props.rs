//! The leading properties of each OpenDSS class in OpenDSS's own order (as
//! `AllPropertyNames` lists them), which positional values and abbreviated
//! names follow. One class a paragraph: `class:`, then its properties.

use std::collections::BTreeMap;
use std::sync::OnceLock;

const ORDER: &str = "
line:
    bus1 bus2 linecode length phases r1 x1 r0 x0 c1 c0 rmatrix xmatrix cmatrix switch rg xg rho
    geometry units spacing wires earthmodel cncables tscables b1 b0 seasons ratings linetype
    normamps emergamps faultrate pctperm repair basefreq enabled like
linecode:
    nphases r1 x1 r0 x0 c1 c0 units rmatrix xmatrix cmatrix basefreq normamps emergamps faultrate
    pctperm repair kron rg xg rho neutral b1 b0 seasons ratings linetype like
transformer:
    phases windings wdg bus conn kv kva tap %r rneut xneut buses conns kvs kvas taps xhl xht xlt
    xscarray thermal n m flrise hsrise %loadloss %noloadloss normhkva emerghkva sub maxtap mintap
    numtaps subname %imag ppm_antifloat %rs bank xfmrcode xrconst x12 x13 x23 leadlag enabled like
xfmrcode:
    phases windings wdg conn kv kva tap %r rneut xneut conns kvs kvas taps xhl xht xlt xscarray
    thermal n m flrise hsrise %loadloss %noloadloss normhkva emerghkva maxtap mintap numtaps %imag
    ppm_antifloat %rs x12 x13 x23 like
load:
    phases bus1 kv kw pf model yearly daily duty growth conn kvar rneut xneut status class vminpu
    vmaxpu vminnorm vminemerg xfkva allocationfactor kva %mean %stddev cvrwatts cvrvars kwh kwhdays
    cfactor cvrcurve numcust zipv %seriesrl relweight vlowpu enabled like
capacitor:
    bus1 bus2 phases kvar kv conn cmatrix cuf r xl harm numsteps states normamps emergamps faultrate
    pctperm repair basefreq enabled like
reactor:
    bus1 bus2 phases kvar kv conn rmatrix xmatrix parallel r x rp z1 z2 z0 z rcurve lcurve lmh
    normamps emergamps faultrate pctperm repair basefreq enabled like
circuit:
    bus1 basekv pu angle frequency phases mvasc3 mvasc1 x1r1 x0r0 isc3 isc1 r1 x1 r0 x0 scantype
    sequence bus2 z1 z0 z2 puz1 puz0 puz2 basemva yearly daily duty model puzideal spectrum basefreq
    enabled like
regcontrol:
    transformer winding vreg band ptratio ctprim r x bus delay reversible revvreg revband revr revx
    tapdelay debugtrace maxtapchange inversetime tapwinding vlimit ptphase revthreshold revdelay
    revneutral eventlog remoteptratio tapnum reset ldc_z rev_z cogen basefreq enabled like
capcontrol:
    element terminal capacitor type ptratio ctratio onsetting offsetting delay voltoverride vmax
    vmin delayoff deadtime ctphase ptphase vbus eventlog usermodel userdata pctminkvar reset
    controlsignal basefreq enabled like
loadshape:
    npts interval mult hour mean stddev csvfile sngfile dblfile action qmult useactual pmax qmax
    sinterval minterval pbase qbase pmult pqcsvfile memorymapping interpolation like
generator:
    phases bus1 kv kw pf kvar model vminpu vmaxpu yearly daily duty dispmode dispvalue conn status
    class vpu maxkvar minkvar pvfactor forceon kva mva enabled like
pvsystem:
    phases bus1 kv irradiance pmpp %pmpp temperature pf conn kvar kva %cutin %cutout effcurve
    p-tcurve %r %x model vminpu vmaxpu balanced limitcurrent yearly daily duty enabled like
wiredata:
    rdc rac runits gmrac gmrunits radius radunits normamps emergamps diam seasons ratings capradius
    like
linegeometry:
    nconds nphases cond wire x h units normamps emergamps reduce spacing wires cncable tscable
    cncables tscables seasons ratings linetype like
linespacing:
    nconds nphases x h units like
";

/// The property order of `class`: empty for a class whose order is not known.
pub(super) fn order(class: &str) -> &'static [&'static str] {
    static TABLE: OnceLock<BTreeMap<&'static str, Vec<&'static str>>> = OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut table = BTreeMap::new();
        let mut class = "";
        for word in ORDER.split_whitespace() {
            match word.strip_suffix(':') {
                Some(name) => class = name,
                None => table.entry(class).or_insert_with(Vec::new).push(word),
            }
        }
        table
    });
    table.get(class).map_or(&[], Vec::as_slice)
}

/// A property's full name: itself when exact, else the first property in
/// the class's order that it abbreviates (as OpenDSS allows), else itself.
pub(super) fn canonical(order: &[&str], key: &str) -> String {
    if order.contains(&key) {
        return key.to_string();
    }
    order.iter().find(|p| p.starts_with(key)).map_or_else(|| key.to_string(), |p| (*p).to_string())
}
