//! Integers of request bodies, read by value: JSON, and the `integer` of the OpenAPI document,
//! make `2.0` the same number as `2`, so a client may send either.

use serde::de::{Deserialize, Deserializer, Error, Unexpected};
use serde_json::Number;

/// `n` as a `T`, if it is a whole number in `T`'s range.
fn whole<T: TryFrom<i64> + TryFrom<u64>>(n: &Number) -> Option<T> {
    if let Some(i) = n.as_i64() {
        return T::try_from(i).ok();
    }
    if let Some(u) = n.as_u64() {
        return T::try_from(u).ok();
    }
    // Floats spell every integer exactly up to 2^53; past it, a float is no one integer.
    const EXACT: f64 = 9_007_199_254_740_992.0;
    let f = n.as_f64()?;
    (f.fract() == 0.0 && f.abs() <= EXACT)
        .then(|| T::try_from(f as i64).ok())
        .flatten()
}

fn read<'de, D: Deserializer<'de>, T: TryFrom<i64> + TryFrom<u64>>(
    number: Number,
) -> Result<T, D::Error> {
    whole(&number).ok_or_else(|| {
        D::Error::invalid_value(
            Unexpected::Other(&format!("number {number}")),
            &format!("an integer of {}", std::any::type_name::<T>()).as_str(),
        )
    })
}

/// One integer (`#[serde(deserialize_with = "whole::one")]`).
pub(crate) fn one<'de, D, T>(deserializer: D) -> Result<T, D::Error>
where
    D: Deserializer<'de>,
    T: TryFrom<i64> + TryFrom<u64>,
{
    read::<D, T>(Number::deserialize(deserializer)?)
}

/// A list of integers (`#[serde(deserialize_with = "whole::many")]`).
pub(crate) fn many<'de, D, T>(deserializer: D) -> Result<Vec<T>, D::Error>
where
    D: Deserializer<'de>,
    T: TryFrom<i64> + TryFrom<u64>,
{
    Vec::<Number>::deserialize(deserializer)?
        .into_iter()
        .map(read::<D, T>)
        .collect()
}

#[cfg(test)]
mod tests {
    use serde::Deserialize;

    #[derive(Debug, PartialEq, Deserialize)]
    struct Counts {
        #[serde(deserialize_with = "super::one")]
        attempt: u32,
        #[serde(deserialize_with = "super::many")]
        seeds: Vec<u64>,
    }

    fn read(json: &str) -> Result<Counts, serde_json::Error> {
        serde_json::from_str(json)
    }

    #[test]
    fn whole_floats_read_as_the_integers_they_spell() {
        let counts = read(r#"{"attempt": 3.0, "seeds": [0, 1.0, 18446744073709551615]}"#);
        assert_eq!(
            counts.ok(),
            Some(Counts {
                attempt: 3,
                seeds: vec![0, 1, u64::MAX]
            })
        );
    }

    #[test]
    fn fractions_and_numbers_out_of_range_are_refused() {
        for json in [
            r#"{"attempt": 2.5, "seeds": []}"#,
            r#"{"attempt": -1, "seeds": []}"#,
            r#"{"attempt": 4294967296, "seeds": []}"#,
            r#"{"attempt": 1, "seeds": [-1.0]}"#,
            r#"{"attempt": 1e300, "seeds": []}"#,
            r#"{"attempt": "1", "seeds": []}"#,
        ] {
            assert!(read(json).is_err(), "{json} refused");
        }
    }
}
