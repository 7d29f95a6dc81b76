//! The input file of `trms sim --open-loop`: a CSV with a header naming `t`, `U_h` and `U_v`
//! (other columns ignored), one row per input change, times increasing. The parser is pure
//! (any reader), so every malformed file is a property test away from a panic or a hang.

use serde::Deserialize;
use std::io::Read;
use thiserror::Error;
use trms_core::Axes;

/// The longest open-loop run a file may ask for: a day of simulated time (at 1 kHz, 86.4 M
/// steps, minutes of CPU). A larger last time is a mistake, not a run that cannot end.
pub const MAX_T_S: f64 = 86_400.0;

#[derive(Debug, Error, PartialEq)]
pub enum InputsError {
    #[error("no header line ({0})")]
    NoHeader(String),
    #[error("missing column `{0}` (need t,U_h,U_v)")]
    MissingColumn(&'static str),
    #[error("line {line}: {reason}")]
    Row { line: u64, reason: String },
    #[error("line {line}: values must be finite")]
    NotFinite { line: u64 },
    #[error("line {line}: t = {t} does not increase (previous {previous})")]
    NotIncreasing { line: u64, t: f64, previous: f64 },
    #[error("line {line}: t = {t} is negative or beyond {MAX_T_S} s")]
    OutOfRange { line: u64, t: f64 },
    #[error("no input rows")]
    Empty,
}

#[derive(Deserialize)]
struct InputRow {
    t: f64,
    #[serde(rename = "U_h")]
    u_h: f64,
    #[serde(rename = "U_v")]
    u_v: f64,
}

/// The rows of an input file: `(t, duty)`, times increasing within `[0, MAX_T_S]`, values
/// finite (duties outside [-1, 1] are kept: the caller warns and the plant clamps them).
pub fn read(rd: impl Read) -> Result<Vec<(f64, Axes<f64>)>, InputsError> {
    let mut rd = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(rd);
    let headers = rd
        .headers()
        .map_err(|e| InputsError::NoHeader(e.to_string()))?
        .clone();
    for need in ["t", "U_h", "U_v"] {
        if !headers.iter().any(|h| h == need) {
            return Err(InputsError::MissingColumn(need));
        }
    }
    let mut data: Vec<(f64, Axes<f64>)> = Vec::new();
    for (i, r) in rd.deserialize::<InputRow>().enumerate() {
        let line = i as u64 + 2;
        let r = r.map_err(|e| InputsError::Row {
            line,
            reason: e.to_string(),
        })?;
        if ![r.t, r.u_h, r.u_v].iter().all(|x| x.is_finite()) {
            return Err(InputsError::NotFinite { line });
        }
        if !(0.0..=MAX_T_S).contains(&r.t) {
            return Err(InputsError::OutOfRange { line, t: r.t });
        }
        if let Some(&(previous, _)) = data.last() {
            if r.t <= previous {
                return Err(InputsError::NotIncreasing {
                    line,
                    t: r.t,
                    previous,
                });
            }
        }
        data.push((r.t, Axes::new(r.u_h, r.u_v)));
    }
    if data.is_empty() {
        return Err(InputsError::Empty);
    }
    Ok(data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_file_with_extra_columns_and_spaces_reads() {
        let d = read("t, U_h, U_v, note\n0, 0.1, 0.2, a\n0.5, -1, 1, b\n".as_bytes()).unwrap();
        assert_eq!(
            d,
            vec![(0.0, Axes::new(0.1, 0.2)), (0.5, Axes::new(-1.0, 1.0))]
        );
    }

    #[test]
    fn each_defect_is_named() {
        let cases: [(&str, InputsError); 6] = [
            ("t,U_h\n0,1\n", InputsError::MissingColumn("U_v")),
            ("t,U_h,U_v\n", InputsError::Empty),
            ("t,U_h,U_v\n0,1,nan\n", InputsError::NotFinite { line: 2 }),
            (
                "t,U_h,U_v\n1,0,0\n1,0,0\n",
                InputsError::NotIncreasing {
                    line: 3,
                    t: 1.0,
                    previous: 1.0,
                },
            ),
            (
                "t,U_h,U_v\n1e12,0,0\n",
                InputsError::OutOfRange { line: 2, t: 1e12 },
            ),
            (
                "t,U_h,U_v\n-1,0,0\n",
                InputsError::OutOfRange { line: 2, t: -1.0 },
            ),
        ];
        for (text, want) in cases {
            assert_eq!(read(text.as_bytes()).unwrap_err(), want, "{text:?}");
        }
        assert!(matches!(
            read("t,U_h,U_v\n0,x,0\n".as_bytes()),
            Err(InputsError::Row { line: 2, .. })
        ));
    }

    proptest! {
        /// Any bytes: rows within the limits, or an error; never a panic.
        #[test]
        fn arbitrary_bytes_read_or_are_refused(bytes in prop::collection::vec(any::<u8>(), 0..600)) {
            if let Ok(d) = read(bytes.as_slice()) {
                prop_assert!(!d.is_empty());
                prop_assert!(d.windows(2).all(|w| w[0].0 < w[1].0));
                prop_assert!(d.iter().all(|(t, u)| (0.0..=MAX_T_S).contains(t) && u.h.is_finite() && u.v.is_finite()));
            }
        }

        /// A well-formed file reads back exactly; one changed cell either still reads or is
        /// refused with its line.
        #[test]
        fn a_valid_file_reads_back(rows in prop::collection::vec((0.001f64..10.0, -2.0f64..2.0, -2.0f64..2.0), 1..40),
                                   junk in "[a-z0-9.eE+-]{0,6}", pick in any::<prop::sample::Index>()) {
            let mut t = 0.0;
            let mut text = String::from("t,U_h,U_v\n");
            let mut want = Vec::new();
            for (dt, h, v) in &rows {
                t += dt;
                text += &format!("{t},{h},{v}\n");
                want.push((t, Axes::new(*h, *v)));
            }
            prop_assert_eq!(read(text.as_bytes()).unwrap(), want);
            let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
            let i = 1 + pick.index(lines.len() - 1);
            lines[i] = lines[i].replacen(',', &format!(",{junk}"), 1);
            match read(lines.join("\n").as_bytes()) {
                Ok(d) => prop_assert_eq!(d.len(), rows.len()),
                Err(InputsError::Row { line, .. })
                | Err(InputsError::NotFinite { line })
                | Err(InputsError::NotIncreasing { line, .. })
                | Err(InputsError::OutOfRange { line, .. }) => prop_assert_eq!(line as usize, i + 1),
                Err(e) => prop_assert!(false, "{e}"),
            }
        }
    }
}
