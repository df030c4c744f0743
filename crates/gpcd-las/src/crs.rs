//! The linear units of a survey's coordinates, read from its CRS records, so that parameters
//! given in metres (`--noise-scale`, `--halo`, classical methods' lengths) mean metres in
//! files stored in feet or US survey feet, and files in degrees are recognised.
//!
//! Sources, first found wins: the OGC WKT VLR (`LASF_Projection` 2112; WKT1 `PROJCS` /
//! `COMPD_CS` / `VERT_CS` / `GEOGCS` and WKT2 `PROJCRS` / `GEOGCRS` with `LENGTHUNIT`), then
//! the GeoTIFF key directory (`LASF_Projection` 34735: `GTModelTypeGeoKey`,
//! `ProjLinearUnitsGeoKey`, `VerticalUnitsGeoKey`). A file with neither is taken to be in
//! metres and says so.

use crate::format::LasLayout;

/// One US survey foot in metres.
pub const US_SURVEY_FOOT: f64 = 1200.0 / 3937.0;
/// One international foot in metres.
pub const FOOT: f64 = 0.3048;

/// Metres per coordinate unit, horizontally and vertically.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Units {
    /// Metres per X/Y unit (`NaN` for geographic coordinates).
    pub horizontal: f64,
    /// Metres per Z unit.
    pub vertical: f64,
    /// X/Y are longitude/latitude in degrees: no metric conversion exists.
    pub geographic: bool,
    /// The horizontal unit's name as the file gives it (`metre`, `foot`, `US survey foot`).
    pub name: String,
    /// Where the units came from: `wkt`, `geokeys`, or `assumed` (no CRS record).
    pub source: &'static str,
}

impl Units {
    /// Metres, assumed for files without a CRS.
    pub fn assumed_metres() -> Units {
        Units {
            horizontal: 1.0,
            vertical: 1.0,
            geographic: false,
            name: "metre".into(),
            source: "assumed",
        }
    }

    /// The units of `layout`'s coordinates.
    pub fn of(layout: &LasLayout) -> Units {
        let projection = |record: u16| {
            layout
                .vlrs
                .iter()
                .find(|v| v.user_id() == "LASF_Projection" && v.record_id() == record)
        };
        if let Some(u) = projection(2112).and_then(|v| from_wkt(&String::from_utf8_lossy(v.data())))
        {
            return u;
        }
        if let Some(u) = projection(34735).and_then(|v| from_geokeys(v.data())) {
            return u;
        }
        Units::assumed_metres()
    }

    /// Whether both axes are in metres.
    pub fn is_metric(&self) -> bool {
        !self.geographic && self.horizontal == 1.0 && self.vertical == 1.0
    }

    /// One line for reports, e.g. `foot (0.3048 m; vertical foot) from wkt`.
    pub fn describe(&self) -> String {
        if self.geographic {
            return format!("degrees (geographic) from {}", self.source);
        }
        let v = if self.vertical == self.horizontal {
            String::new()
        } else {
            format!("; vertical {} m", self.vertical)
        };
        format!(
            "{} ({} m{v}) from {}",
            self.name, self.horizontal, self.source
        )
    }
}

/// A WKT node: `NAME[arg, …]`, arguments being quoted strings, numbers or nodes.
#[derive(Debug)]
enum Wkt {
    Node(String, Vec<Wkt>),
    Text(String),
    Number(f64),
}

impl Wkt {
    fn name(&self) -> Option<&str> {
        match self {
            Wkt::Node(n, _) => Some(n),
            _ => None,
        }
    }
    fn children(&self) -> &[Wkt] {
        match self {
            Wkt::Node(_, c) => c,
            _ => &[],
        }
    }
    fn child(&self, names: &[&str]) -> Option<&Wkt> {
        self.children()
            .iter()
            .find(|c| c.name().is_some_and(|n| names.contains(&n)))
    }
    /// A `UNIT["name", factor]` node as (name, metres or radians per unit).
    fn unit(&self) -> Option<(String, f64)> {
        let c = self.children();
        let name = match c.first()? {
            Wkt::Text(t) => t.clone(),
            _ => return None,
        };
        match c.get(1)? {
            Wkt::Number(f) if *f > 0.0 && f.is_finite() => Some((name, *f)),
            _ => None,
        }
    }
}

/// Parses WKT (1 or 2) into a tree; `None` if it is not well formed.
fn parse_wkt(s: &str) -> Option<Wkt> {
    let b = s.trim_end_matches('\0').as_bytes();
    let mut pos = 0usize;
    let node = parse_node(b, &mut pos, 0)?;
    Some(node)
}

fn skip_ws(b: &[u8], pos: &mut usize) {
    while *pos < b.len() && b[*pos].is_ascii_whitespace() {
        *pos += 1;
    }
}

fn parse_node(b: &[u8], pos: &mut usize, depth: usize) -> Option<Wkt> {
    if depth > 64 {
        return None;
    }
    skip_ws(b, pos);
    let start = *pos;
    while *pos < b.len() && (b[*pos].is_ascii_alphanumeric() || b[*pos] == b'_') {
        *pos += 1;
    }
    let name = std::str::from_utf8(&b[start..*pos])
        .ok()?
        .to_ascii_uppercase();
    skip_ws(b, pos);
    if name.is_empty() || *pos >= b.len() || !matches!(b[*pos], b'[' | b'(') {
        return None;
    }
    let close = if b[*pos] == b'[' { b']' } else { b')' };
    *pos += 1;
    let mut args = Vec::new();
    loop {
        skip_ws(b, pos);
        let c = *b.get(*pos)?;
        if c == close {
            *pos += 1;
            return Some(Wkt::Node(name, args));
        }
        if c == b',' {
            *pos += 1;
            continue;
        }
        if c == b'"' {
            *pos += 1;
            let s0 = *pos;
            // A doubled quote is a literal quote inside the string.
            loop {
                let q = *b.get(*pos)?;
                if q == b'"' {
                    if b.get(*pos + 1) == Some(&b'"') {
                        *pos += 2;
                        continue;
                    }
                    break;
                }
                *pos += 1;
            }
            let text = String::from_utf8_lossy(&b[s0..*pos]).replace("\"\"", "\"");
            *pos += 1;
            args.push(Wkt::Text(text));
        } else if c == b'-' || c == b'+' || c == b'.' || c.is_ascii_digit() {
            let s0 = *pos;
            while *pos < b.len() && !matches!(b[*pos], b',' | b']' | b')') {
                *pos += 1;
            }
            let t = std::str::from_utf8(&b[s0..*pos]).ok()?.trim();
            args.push(Wkt::Number(t.parse().ok()?));
        } else if c.is_ascii_alphabetic() {
            // A node, or a bare keyword (WKT1 axis directions: NORTH, EAST).
            let s0 = *pos;
            let mut p = *pos;
            while p < b.len() && (b[p].is_ascii_alphanumeric() || b[p] == b'_') {
                p += 1;
            }
            let mut q = p;
            while q < b.len() && b[q].is_ascii_whitespace() {
                q += 1;
            }
            if q < b.len() && matches!(b[q], b'[' | b'(') {
                args.push(parse_node(b, pos, depth + 1)?);
            } else {
                *pos = p;
                args.push(Wkt::Text(String::from_utf8_lossy(&b[s0..p]).into_owned()));
            }
        } else {
            return None;
        }
    }
}

/// The linear unit of a projected or vertical CRS node: WKT1 `UNIT` among its children, WKT2
/// `LENGTHUNIT` among its children or inside its `CS` axes.
fn linear_unit(crs: &Wkt) -> Option<(String, f64)> {
    if let Some(u) = crs.child(&["UNIT", "LENGTHUNIT"]) {
        return u.unit();
    }
    crs.children()
        .iter()
        .filter(|c| c.name() == Some("AXIS"))
        .find_map(|a| a.child(&["LENGTHUNIT", "UNIT"]).and_then(Wkt::unit))
}

const PROJECTED: &[&str] = &["PROJCS", "PROJCRS", "PROJECTEDCRS"];
const GEOGRAPHIC: &[&str] = &["GEOGCS", "GEOGCRS", "GEOGRAPHICCRS", "GEODCRS", "GEOCCS"];
const VERTICAL: &[&str] = &["VERT_CS", "VERTCS", "VERTCRS", "VERTICALCRS"];

/// Units from a WKT string; `None` when it names no usable CRS.
fn from_wkt(s: &str) -> Option<Units> {
    let root = parse_wkt(s)?;
    let parts: Vec<&Wkt> = match root.name()? {
        "COMPD_CS" | "COMPOUNDCRS" => root
            .children()
            .iter()
            .filter(|c| matches!(c, Wkt::Node(..)))
            .collect(),
        _ => vec![&root],
    };
    let is = |w: &Wkt, set: &[&str]| w.name().is_some_and(|n| set.contains(&n));
    let horizontal = parts
        .iter()
        .find(|p| is(p, PROJECTED) || is(p, GEOGRAPHIC))?;
    let vertical = parts
        .iter()
        .find(|p| is(p, VERTICAL))
        .and_then(|v| linear_unit(v));
    if is(horizontal, GEOGRAPHIC) {
        return Some(Units {
            horizontal: f64::NAN,
            vertical: vertical.map_or(1.0, |v| v.1),
            geographic: true,
            name: "degree".into(),
            source: "wkt",
        });
    }
    let (name, h) = linear_unit(horizontal)?;
    Some(Units {
        horizontal: h,
        vertical: vertical.map_or(h, |v| v.1),
        geographic: false,
        name,
        source: "wkt",
    })
}

/// EPSG linear unit codes GeoTIFF uses.
fn epsg_linear_unit(code: u16) -> Option<(&'static str, f64)> {
    match code {
        9001 => Some(("metre", 1.0)),
        9002 => Some(("foot", FOOT)),
        9003 => Some(("US survey foot", US_SURVEY_FOOT)),
        9036 => Some(("kilometre", 1000.0)),
        _ => None,
    }
}

/// Units from a GeoKeyDirectoryTag payload (u16 values: a 4-value header, then 4 per key).
fn from_geokeys(data: &[u8]) -> Option<Units> {
    let v: Vec<u16> = data
        .chunks_exact(2)
        .map(|c| u16::from_le_bytes([c[0], c[1]]))
        .collect();
    let n = *v.get(3)? as usize;
    let key = |id: u16| {
        (1..=n).find_map(|k| {
            let e = v.get(4 * k..4 * k + 4)?;
            // Location 0: the value is stored in the entry itself.
            (e[0] == id && e[1] == 0).then_some(e[3])
        })
    };
    let model = key(1024);
    if model == Some(2) {
        return Some(Units {
            horizontal: f64::NAN,
            vertical: key(4099).and_then(epsg_linear_unit).map_or(1.0, |u| u.1),
            geographic: true,
            name: "degree".into(),
            source: "geokeys",
        });
    }
    let (name, h) = epsg_linear_unit(key(3076)?)?;
    let vertical = key(4099).and_then(epsg_linear_unit).map_or(h, |u| u.1);
    Some(Units {
        horizontal: h,
        vertical,
        geographic: false,
        name: name.into(),
        source: "geokeys",
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wkt1_projected_in_feet() {
        let wkt = r#"PROJCS["NAD_1983_HARN_Lambert_Conformal_Conic",GEOGCS["GCS_North_American_1983_HARN",DATUM["NAD83",SPHEROID["GRS_1980",6378137,298.257222101,AUTHORITY["EPSG","7019"]]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Lambert_Conformal_Conic_2SP"],PARAMETER["false_easting",1312335.958005249],UNIT["foot",0.3048,AUTHORITY["EPSG","9002"]]]"#;
        let u = from_wkt(wkt).unwrap();
        assert_eq!(
            (u.horizontal, u.vertical, u.geographic),
            (0.3048, 0.3048, false)
        );
        assert_eq!(u.name, "foot");
        assert!(
            u.describe().contains("foot (0.3048 m) from wkt"),
            "{}",
            u.describe()
        );
    }

    #[test]
    fn wkt1_compound_with_vertical_us_feet_and_axes() {
        let wkt = r#"COMPD_CS["NAD83 / UTM 10N + NAVD88 height (ftUS)",PROJCS["NAD83 / UTM zone 10N",GEOGCS["NAD83",DATUM["North_American_Datum_1983",SPHEROID["GRS 1980",6378137,298.257222101]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]],PROJECTION["Transverse_Mercator"],UNIT["metre",1],AXIS["Easting",EAST],AXIS["Northing",NORTH]],VERT_CS["NAVD88 height (ftUS)",VERT_DATUM["North American Vertical Datum 1988",2005],UNIT["US survey foot",0.304800609601219],AXIS["Gravity-related height",UP]]]"#;
        let u = from_wkt(wkt).unwrap();
        assert_eq!(u.horizontal, 1.0);
        assert!((u.vertical - US_SURVEY_FOOT).abs() < 1e-12);
        assert!(!u.is_metric());
    }

    #[test]
    fn wkt_geographic_and_wkt2() {
        let g = from_wkt(r#"GEOGCS["WGS 84",DATUM["WGS_1984",SPHEROID["WGS 84",6378137,298.257223563]],PRIMEM["Greenwich",0],UNIT["degree",0.0174532925199433]]"#).unwrap();
        assert!(g.geographic);
        assert!(g.describe().contains("degrees"));
        let w2 = r#"PROJCRS["NAD83(2011) / Oregon GIC Lambert (ft)",BASEGEOGCRS["NAD83(2011)",DATUM["NAD83 (National Spatial Reference System 2011)",ELLIPSOID["GRS 1980",6378137,298.257222101,LENGTHUNIT["metre",1]]],ANGLEUNIT["degree",0.0174532925199433]],CONVERSION["Oregon GIC Lambert (ft)",METHOD["Lambert Conic Conformal (2SP)"]],CS[Cartesian,2],AXIS["easting (X)",east,ORDER[1],LENGTHUNIT["foot",0.3048]],AXIS["northing (Y)",north,ORDER[2],LENGTHUNIT["foot",0.3048]]]"#;
        let u = from_wkt(w2).unwrap();
        assert_eq!((u.horizontal, u.name.as_str()), (0.3048, "foot"));
        assert!(from_wkt("not wkt").is_none());
        assert!(from_wkt("PROJCS[\"unterminated\",UNIT[\"foot\",0.3048]").is_none());
        assert!(from_wkt("PROJCS[\"no unit\"]").is_none());
    }

    fn geokeys(keys: &[(u16, u16)]) -> Vec<u8> {
        let mut v = vec![1u16, 1, 0, keys.len() as u16];
        for &(id, val) in keys {
            v.extend([id, 0, 1, val]);
        }
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn geokey_units() {
        let u = from_geokeys(&geokeys(&[(1024, 1), (3076, 9003), (4099, 9001)])).unwrap();
        assert!((u.horizontal - US_SURVEY_FOOT).abs() < 1e-15);
        assert_eq!(u.vertical, 1.0);
        let m = from_geokeys(&geokeys(&[(1024, 1), (3076, 9001)])).unwrap();
        assert!(m.is_metric());
        assert!(from_geokeys(&geokeys(&[(1024, 2)])).unwrap().geographic);
        // No linear unit key (or an unknown code): not decided here.
        assert!(from_geokeys(&geokeys(&[(1024, 1), (3072, 26910)])).is_none());
        assert!(from_geokeys(&geokeys(&[(1024, 1), (3076, 9999)])).is_none());
        // A lying key count stops at the data's end.
        let mut bad = geokeys(&[(3076, 9002)]);
        bad[6] = 200;
        assert_eq!(from_geokeys(&bad).unwrap().horizontal, FOOT);
        assert!(from_geokeys(&[1, 0]).is_none());
    }
}
