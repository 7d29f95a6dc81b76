//! Every input a user can hand the contract's parsers ends in a value or an error, never a
//! panic: stack configurations (arbitrary text, and valid files with a key or value changed)
//! and sample logs (arbitrary bytes, and valid logs damaged or cut).

use proptest::prelude::*;
use trms_contract::binlog::{read_all, write_header, write_sample, LogError};
use trms_contract::samples::{CommandV2, MeasurementV2, Stamp};
use trms_contract::stack::StackConfig;

fn valid_toml() -> String {
    StackConfig::default().to_toml_string()
}

/// The lines of the default configuration with `key = value` pairs.
fn assignments() -> Vec<(usize, String)> {
    valid_toml()
        .lines()
        .enumerate()
        .filter(|(_, l)| l.contains(" = "))
        .map(|(i, l)| (i, l.split(" = ").next().unwrap_or("").to_string()))
        .collect()
}

fn value() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("-1".to_string()),
        Just("0".to_string()),
        Just("nan".to_string()),
        Just("inf".to_string()),
        Just("1e308".to_string()),
        Just("18446744073709551616".to_string()),
        Just("\"\"".to_string()),
        Just("\"x y\"".to_string()),
        Just("[]".to_string()),
        Just("[[1.0, 0.5]]".to_string()),
        Just("{ h = 1.0 }".to_string()),
        Just("true".to_string()),
        (-1e6..1e6f64).prop_map(|x| x.to_string()),
        any::<i64>().prop_map(|x| x.to_string()),
        "[a-z]{0,12}".prop_map(|s| format!("\"{s}\"")),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, .. ProptestConfig::default() })]

    #[test]
    fn arbitrary_text_is_a_config_or_an_error(text in ".{0,400}") {
        let _ = StackConfig::from_toml_str(&text);
    }

    #[test]
    fn a_changed_value_is_accepted_or_refused_with_a_message(pick in any::<prop::sample::Index>(), v in value()) {
        let text = valid_toml();
        let a = assignments();
        let (line, key) = &a[pick.index(a.len())];
        let changed: Vec<String> = text
            .lines()
            .enumerate()
            .map(|(i, l)| if i == *line { format!("{key} = {v}") } else { l.to_string() })
            .collect();
        match StackConfig::from_toml_str(&changed.join("\n")) {
            Ok(c) => prop_assert!(c.validate().is_ok()),
            Err(e) => prop_assert!(!e.to_string().trim().is_empty()),
        }
    }

    #[test]
    fn arbitrary_bytes_are_not_a_log_or_read_without_panic(mut bytes in prop::collection::vec(any::<u8>(), 0..2000), with_header in any::<bool>()) {
        if with_header {
            let mut h = Vec::new();
            write_header(&mut h).unwrap();
            h.extend(bytes);
            bytes = h;
        }
        match read_all(&bytes[..], |_| {}) {
            Ok(rep) => prop_assert!(rep.frames as usize * 11 <= bytes.len()),
            Err(LogError::NotALog) => prop_assert!(!with_header),
            Err(e) => prop_assert!(false, "{e}"),
        }
    }

    #[test]
    fn a_damaged_log_loses_only_damaged_frames(flips in prop::collection::vec((any::<prop::sample::Index>(), 1u8..), 0..20), cut in 0usize..400) {
        let mut buf = Vec::new();
        write_header(&mut buf).unwrap();
        for k in 0..100u64 {
            let stamp = Stamp { seq: k, ..Default::default() };
            write_sample(&mut buf, &MeasurementV2 { stamp, ..Default::default() }).unwrap();
            write_sample(&mut buf, &CommandV2 { stamp, ..Default::default() }).unwrap();
        }
        let n = buf.len();
        for (i, x) in &flips {
            // Leave the file header alone (a damaged header is "not a log", tested above).
            let at = 16 + i.index(n - 16);
            buf[at] ^= x;
        }
        buf.truncate(n - cut.min(n - 16));
        let mut seqs = Vec::new();
        let rep = read_all(&buf[..], |f| seqs.push(f.seq())).unwrap();
        // Each flipped byte damages at most the frame it is in (the reader resynchronises on
        // the next frame's magic); the cut costs the frames it removes (>= 147 bytes each).
        let lost = flips.len() as u64 + (cut as u64).div_ceil(147);
        prop_assert!(rep.frames >= 200u64.saturating_sub(lost), "{rep:?}, lost at most {lost}");
        // A damaged frame is never read as a sample (CRC-32).
        prop_assert!(seqs.iter().all(|s| *s < 100));
    }
}
